"""Regenerate the RPC variants in this folder from the real IKONOS file in ../shared/data.

Each variant is the same camera as ``cameras/rpc/rpc_IKONOS.txt`` written the way another vendor
writes RPC text, with the coefficients rescaled so that the model is mathematically identical:

* ``planet_negative_lat_scale.txt``: Planet style (bare numbers, no units or padding) with a
  negative LAT_SCALE; every coefficient of a term with an odd power of P changes sign.
* ``skysat_unit_scales.txt``: SkySat style with LAT_SCALE = LONG_SCALE = 1; a term
  ``L^a P^b H^c`` has its coefficient divided by ``lon_scale^a lat_scale^b``.

Run: ``.venv/bin/python tests/data/rpc_bad/make_variants.py`` from the repository root.
"""

from pathlib import Path

import numpy as np

from cameras.rpc import RPC_TERMS
from cameras.rpc_io import read_rpc_text

HERE = Path(__file__).resolve().parent
SOURCE = HERE.parents[3] / "shared" / "data" / "cameras" / "rpc" / "rpc_IKONOS.txt"
NAMES = ("LINE_NUM_COEFF", "LINE_DEN_COEFF", "SAMP_NUM_COEFF", "SAMP_DEN_COEFF")


def write(path, cam, lat_scale, lon_scale, coeffs):
    head = [
        ("LINE_OFF", cam.line_off), ("SAMP_OFF", cam.samp_off), ("LAT_OFF", cam.lat_off),
        ("LONG_OFF", cam.lon_off), ("HEIGHT_OFF", cam.height_off), ("LINE_SCALE", cam.line_scale),
        ("SAMP_SCALE", cam.samp_scale), ("LAT_SCALE", lat_scale), ("LONG_SCALE", lon_scale),
        ("HEIGHT_SCALE", cam.height_scale),
    ]
    lines = [f"{k}: {v:.17g}" for k, v in head]
    for name, row in zip(NAMES, coeffs):
        lines += [f"{name}_{i}: {v:.17g}" for i, v in enumerate(row, start=1)]
    path.write_text("\n".join(lines) + "\n")


def main():
    cam = read_rpc_text(SOURCE)
    p_power = np.array([e[1] for e in RPC_TERMS])
    l_power = np.array([e[0] for e in RPC_TERMS])
    neg = cam.coeffs * np.where(p_power % 2 == 1, -1.0, 1.0)
    write(HERE / "planet_negative_lat_scale.txt", cam, -cam.lat_scale, cam.lon_scale, neg)
    unit = cam.coeffs / (cam.lon_scale ** l_power * cam.lat_scale ** p_power)
    write(HERE / "skysat_unit_scales.txt", cam, 1.0, 1.0, unit)


if __name__ == "__main__":
    main()
