"""Lunar photometric functions shared by the scene simulator and the neural surface.

Every function takes numpy arrays **or** torch tensors (and Python floats) and returns the same
kind, in the input's floating dtype (float64 stays float64). They are written so that automatic
differentiation never produces NaN: at ``mu = 0``, ``mu0 = 0``, ``mu0 + mu = 0``, at zero phase
(``sun == view``) and for grazing geometry every branch that is not selected is still finite.

Angles and names
----------------
``mu0 = cos(i)`` (incidence: normal to sun), ``mu = cos(e)`` (emission: normal to viewer) and the
phase angle ``alpha`` (sun to viewer, seen from the surface) **in degrees**, as McEwen's
polynomial is written. :func:`photometric_angles` computes them from unit vectors.

The reflectance ``R`` returned is a *radiance factor per unit albedo*: a surface of albedo
``A`` has ``I/F = A * R(mu0, mu, alpha)``. For ``lambert``, ``lommel-seeliger`` and
``lunar-lambert`` ``R(1, 1, 0) = 1``; Hapke's ``R`` already carries its single-scattering albedo
``w`` (so the albedo it is multiplied by is a relative factor, ~1). Where the sun is below the
local horizon (``mu0 <= 0``) ``R = 0``; ``mu`` is clamped to ``>= 0``.

Models (select by name with :func:`reflectance`; :data:`REFLECTANCE_MODELS`)
---------------------------------------------------------------------------
* ``"lambert"``: ``R = mu0``.
* ``"lommel-seeliger"``: ``R = 2 mu0 / (mu0 + mu)`` (lunar-Lambert with ``L = 1``).
* ``"lunar-lambert"``: ``R = 2 L mu0 / (mu0 + mu) + (1 - L) mu0`` with McEwen's (1991)
  ``L(alpha) = 1 - 0.019 alpha + 2.42e-4 alpha^2 - 1.46e-6 alpha^3``, alpha in degrees,
  clamped to [0, 1] (the cubic leaves that range only beyond ~104 deg of phase).
* ``"hapke"``: see :func:`hapke`.

A fifth, *parametric* form is learned per scene where no model is given
(:class:`LunarLambertFamily`): lunar-Lambert whose ``L(alpha)`` departs from McEwen's by a
learned offset and slope, times a learned phase factor ``f(alpha)``. It holds Lambert
(``L = 0``), Lommel-Seeliger (``L = 1``) and McEwen's lunar-Lambert exactly and approximates
Hapke's function over one scene's phase angles.

>>> import numpy as np
>>> float(lunar_lambert(np.float64(1.0), np.float64(1.0), np.float64(0.0)))
1.0
>>> round(float(mcewen_L(60.0)), 5)
0.41584
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "REFLECTANCE_MODELS",
    "HAPKE_DEFAULTS",
    "MCEWEN_COEFFS",
    "mcewen_L",
    "lambert",
    "lommel_seeliger",
    "lunar_lambert",
    "hapke",
    "reflectance",
    "photometric_angles",
    "check_model",
    "LunarLambertFamily",
    "hapke_phase_slope",
]

#: the selectable reflectance models, by name
REFLECTANCE_MODELS = ("lambert", "lommel-seeliger", "lunar-lambert", "hapke")

#: Hapke parameters used when none are given (DESIGN.md; the Ames Stereo Pipeline sfs defaults)
HAPKE_DEFAULTS = {"w": 0.68, "b": 0.17, "c": 0.62, "B0": 0.52, "h": 0.52}

#: McEwen (1991) lunar-Lambert limb-darkening polynomial in alpha (degrees): c0..c3
MCEWEN_COEFFS = (1.0, -0.019, 2.42e-4, -1.46e-6)

_TINY = 1e-12  # below this, mu0 + mu counts as zero (no light reaches the viewer)


# ---- numpy / torch dispatch -----------------------------------------------------------------

def _is_torch(x) -> bool:
    return type(x).__module__.split(".")[0] == "torch"


def _backend(*xs):
    """The array module of the inputs: torch if any input is a tensor, else numpy."""
    for x in xs:
        if _is_torch(x):
            import torch

            return torch
    return np


def _as_array(x, xp, like=None):
    """``x`` as a floating array of module ``xp`` (numpy: float64 unless already float32)."""
    if xp is np:
        arr = np.asarray(x)
        return arr if arr.dtype in (np.float32, np.float64) else arr.astype(np.float64)
    if _is_torch(x):
        return x if x.is_floating_point() else x.double()
    ref = like if like is not None else None
    dtype = ref.dtype if ref is not None else xp.float64
    device = ref.device if ref is not None else None
    return xp.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype, device=device)


def _first_tensor(*xs):
    for x in xs:
        if _is_torch(x):
            return x
    return None


def _prep(*xs):
    """Convert all inputs to one backend; returns ``(xp, converted...)``."""
    xp = _backend(*xs)
    like = _first_tensor(*xs)
    return (xp, *[_as_array(x, xp, like) for x in xs])


def _clamp(x, xp, lo=None, hi=None):
    if xp is np:
        return np.clip(x, lo, hi)
    return xp.clamp(x, min=lo, max=hi)


def _where(cond, a, b, xp):
    return xp.where(cond, a, b)


def _safe_div(num, den, xp, tiny=_TINY):
    """``num / den`` where ``den > tiny``, else 0; the unselected branch divides by 1."""
    ok = den > tiny
    one = xp.ones_like(den)
    return _where(ok, num / _where(ok, den, one, xp), xp.zeros_like(num * den), xp)


# ---- models ---------------------------------------------------------------------------------

def mcewen_L(alpha_deg):
    """McEwen's (1991) lunar-Lambert weight ``L(alpha)``, clamped to [0, 1].

    ``L = 1 - 0.019 a + 2.42e-4 a^2 - 1.46e-6 a^3`` with ``a`` the phase angle in degrees
    (DESIGN.md; the Ames Stereo Pipeline ``sfs`` uses the same coefficients). ``L(0) = 1``
    (pure Lommel-Seeliger at opposition); L falls to 0 near 104 deg, where the model becomes
    Lambertian.

    Parameters
    ----------
    alpha_deg:
        Phase angle(s) in degrees, any shape.

    Returns
    -------
    ``L`` of the same shape (and backend) as the input.
    """
    xp, a = _prep(alpha_deg)
    c0, c1, c2, c3 = MCEWEN_COEFFS
    return _clamp(c0 + a * (c1 + a * (c2 + a * c3)), xp, 0.0, 1.0)


def lambert(mu0, mu=None, alpha_deg=None):
    """Lambert: ``R = max(mu0, 0)``; ``mu`` and ``alpha_deg`` are accepted and ignored."""
    xp, m0 = _prep(mu0)
    return _clamp(m0, xp, 0.0)


def lommel_seeliger(mu0, mu, alpha_deg=None):
    """Lommel-Seeliger: ``R = 2 mu0 / (mu0 + mu)`` (0 where ``mu0 <= 0``).

    Normalised so that ``R(1, 1) = 1``, like lunar-Lambert with ``L = 1``.
    """
    xp, m0, m = _prep(mu0, mu)
    m0 = _clamp(m0, xp, 0.0)
    m = _clamp(m, xp, 0.0)
    return 2.0 * _safe_div(m0, m0 + m, xp)


def lunar_lambert(mu0, mu, alpha_deg, L=None):
    """McEwen's lunar-Lambert: ``R = 2 L mu0 / (mu0 + mu) + (1 - L) mu0``.

    Parameters
    ----------
    mu0, mu:
        Cosines of the incidence and emission angles (clamped to ``>= 0``).
    alpha_deg:
        Phase angle in degrees; gives ``L = mcewen_L(alpha_deg)`` unless ``L`` is passed.
    L:
        Optional explicit weight (scalar or array) replacing McEwen's polynomial.

    Returns
    -------
    ``R`` (broadcast shape), 0 where ``mu0 <= 0``.
    """
    xp, m0, m, a = _prep(mu0, mu, alpha_deg)
    weight = mcewen_L(a) if L is None else _as_array(L, xp, _first_tensor(m0, m, a))
    m0 = _clamp(m0, xp, 0.0)
    m = _clamp(m, xp, 0.0)
    return 2.0 * weight * _safe_div(m0, m0 + m, xp) + (1.0 - weight) * m0


def _hapke_H(x, w, xp):
    """Hapke's (1981) closed-form approximation ``H(x) = (1 + 2x) / (1 + 2x sqrt(1 - w))``."""
    gamma = math.sqrt(max(1.0 - float(w), 0.0))
    return (1.0 + 2.0 * x) / (1.0 + 2.0 * x * gamma)


def hapke(mu0, mu, alpha_deg, w=None, b=None, c=None, B0=None, h=None):
    """Hapke's radiance factor without macroscopic roughness, as ``I/F``.

    The variant of the Ames Stereo Pipeline ``sfs`` (its ``computeHapkeReflectanceFromNormal``,
    which cites McGuire & Hapke 1995, Johnson et al. 2006 and Jacquemoud et al. 1992), written
    here as a radiance factor (``pi`` times the bidirectional reflectance)::

        R = (w / 4) * mu0 / (mu0 + mu) * [(1 + B(g)) P(g) + H(mu0) H(mu) - 1]

    * two-term Henyey-Greenstein phase function (Johnson et al. 2006 convention, ``c`` weights
      the backward lobe)::

          P(g) = (1 - c) (1 - b^2) / (1 + 2 b cos g + b^2)^1.5
               + c       (1 - b^2) / (1 - 2 b cos g + b^2)^1.5

    * shadow-hiding opposition surge ``B(g) = B0 / (1 + tan(g / 2) / h)``;
    * Chandrasekhar's H function in Hapke's (1981) approximation
      ``H(x) = (1 + 2x) / (1 + 2 x sqrt(1 - w))``.

    Parameters default to :data:`HAPKE_DEFAULTS` (w 0.68, b 0.17, c 0.62, B0 0.52, h 0.52).
    ``alpha_deg`` is the phase angle ``g`` in degrees (clamped below 179.9 deg so ``tan`` stays
    finite). ``R = 0`` where ``mu0 <= 0``.
    """
    p = dict(HAPKE_DEFAULTS)
    for key, val in (("w", w), ("b", b), ("c", c), ("B0", B0), ("h", h)):
        if val is not None:
            p[key] = float(val)
    xp, m0, m, a = _prep(mu0, mu, alpha_deg)
    m0 = _clamp(m0, xp, 0.0)
    m = _clamp(m, xp, 0.0)
    g = _clamp(a, xp, 0.0, 179.9) * (math.pi / 180.0)
    cos_g = xp.cos(g)
    bb = p["b"]
    p_g = ((1.0 - p["c"]) * (1.0 - bb * bb) / (1.0 + 2.0 * bb * cos_g + bb * bb) ** 1.5
           + p["c"] * (1.0 - bb * bb) / (1.0 - 2.0 * bb * cos_g + bb * bb) ** 1.5)
    b_g = p["B0"] / (1.0 + xp.tan(0.5 * g) / p["h"])
    multiple = _hapke_H(m0, p["w"], xp) * _hapke_H(m, p["w"], xp) - 1.0
    return 0.25 * p["w"] * _safe_div(m0, m0 + m, xp) * ((1.0 + b_g) * p_g + multiple)


_MODEL_FUNCS = {
    "lambert": lambda mu0, mu, a, **k: lambert(mu0, mu, a),
    "lommel-seeliger": lambda mu0, mu, a, **k: lommel_seeliger(mu0, mu, a),
    "lunar-lambert": lambda mu0, mu, a, **k: lunar_lambert(mu0, mu, a, **k),
    "hapke": lambda mu0, mu, a, **k: hapke(mu0, mu, a, **k),
}


def check_model(model: str) -> str:
    """Return ``model`` if it names a reflectance model, else raise :class:`ConfigError`."""
    from .errors import ConfigError

    if model not in _MODEL_FUNCS:
        raise ConfigError(f"unknown reflectance model {model!r}; use one of {', '.join(REFLECTANCE_MODELS)}")
    return model


def reflectance(model: str, mu0, mu, alpha_deg, **params):
    """``R(mu0, mu, alpha)`` of the named model (see the module docstring).

    ``params`` are the model's parameters: ``L`` for ``lunar-lambert`` (overrides McEwen's
    polynomial), ``w, b, c, B0, h`` for ``hapke``; the other models take none.
    Raises :class:`lunar_satnerf.errors.ConfigError` for an unknown model name.
    """
    check_model(model)
    if model in ("lambert", "lommel-seeliger") and params:
        from .errors import ConfigError

        raise ConfigError(f"reflectance model {model!r} takes no parameters, got {sorted(params)}")
    return _MODEL_FUNCS[model](mu0, mu, alpha_deg, **params)


def hapke_phase_slope(alpha_deg: float, span_deg: float = 10.0, **params) -> float:
    """Log-slope per 60 deg of phase of Hapke's brightness relative to McEwen's lunar-Lambert.

    ``d ln(R_hapke / R_lunar-lambert) / d alpha`` times 60 deg at ``alpha_deg``, for the mirror
    geometry ``mu0 = mu = cos(alpha / 2)`` (a flat surface seen and lit at half the phase angle
    from its normal each), by a central difference over ``span_deg``; Hapke's parameters default
    to :data:`HAPKE_DEFAULTS`. It is the prior mean of :class:`LunarLambertFamily`'s phase
    slope: the lunar phase curve of the Hapke parameters that lunar work uses.

    >>> round(hapke_phase_slope(60.0), 3)
    -0.099
    """
    def log_ratio(a):
        a = min(max(a, 0.5), 150.0)
        m = math.cos(math.radians(a / 2.0))
        return math.log(float(hapke(m, m, a, **params)) / float(lunar_lambert(m, m, a)))

    return (log_ratio(alpha_deg + span_deg / 2) - log_ratio(alpha_deg - span_deg / 2)) / span_deg * 60.0


class LunarLambertFamily:
    r"""Lunar-Lambert with a learned ``L(alpha)`` and phase factor: a photometric function whose
    few parameters are fitted per scene.

    .. math::

        R = f(\alpha) \Big[ \frac{2 L(\alpha) \mu_0}{\mu_0 + \mu} + (1 - L(\alpha)) \mu_0 \Big],
        \quad L(\alpha) = \operatorname{clip}\big(L_{McEwen}(\alpha) + l_0 + l_1 a, 0, 1\big),
        \quad f(\alpha) = \exp(f_1 a),

    with ``a = (alpha - alpha_ref) / 60 deg`` and ``alpha_ref`` the scene's median phase (so
    ``f = 1`` there and the albedo keeps the overall brightness). ``theta = (l0, l1, f1)``: at 0 it
    is McEwen's (1991) lunar-Lambert; ``l0 = 1 - L_McEwen`` gives Lommel-Seeliger, ``L = 0`` Lambert.

    Priors (:attr:`prior_mean`, :attr:`prior_sigma`), from the lunar literature: ``L`` about
    McEwen's (1991) polynomial ``L(alpha) = 1 - 0.019 alpha + 2.42e-4 alpha^2 - 1.46e-6 alpha^3``
    (DESIGN.md), with a width (0.5 for ``l0``, 0.5 per 60 deg for ``l1``) that admits the Lambert
    and Lommel-Seeliger limits; the phase slope about the one Hapke's function with the lunar
    parameters of the Ames Stereo Pipeline's ``sfs`` (w 0.68, b 0.17, c 0.62, B0 0.52, h 0.52;
    Johnson et al. 2006, McGuire & Hapke 1995) shows relative to lunar-Lambert at
    ``alpha_ref`` (:func:`hapke_phase_slope`), with a width of 1 e-fold per 60 deg.

    Parameters
    ----------
    theta:
        ``(3,)`` tensor or array ``(l0, l1, f1)``.
    alpha_ref_deg:
        Reference phase angle, degrees.

    >>> fam = LunarLambertFamily(np.zeros(3), 40.0)
    >>> bool(np.isclose(fam(0.8, 0.9, 40.0), lunar_lambert(0.8, 0.9, 40.0)))
    True
    """

    #: names of the parameters, in order
    NAMES = ("L_offset", "L_slope_per_60deg", "phase_slope_per_60deg")
    #: prior widths of ``(l0, l1, f1)``
    SIGMA = (0.5, 0.5, 1.0)

    def __init__(self, theta, alpha_ref_deg: float):
        self.theta = theta
        self.alpha_ref_deg = float(alpha_ref_deg)

    @property
    def prior_mean(self) -> tuple[float, float, float]:
        return (0.0, 0.0, hapke_phase_slope(self.alpha_ref_deg))

    @property
    def prior_sigma(self) -> tuple[float, float, float]:
        return self.SIGMA

    def L(self, alpha_deg):
        """``L(alpha)`` in [0, 1] (same backend as ``alpha_deg``)."""
        xp, a = _prep(alpha_deg)
        l0, l1 = self.theta[0], self.theta[1]
        return _clamp(mcewen_L(a) + l0 + l1 * (a - self.alpha_ref_deg) / 60.0, xp, 0.0, 1.0)

    def __call__(self, mu0, mu, alpha_deg):
        """``R(mu0, mu, alpha)`` (broadcast shape; the backend of the inputs)."""
        xp, m0, m, a = _prep(mu0, mu, alpha_deg)
        f = xp.exp(self.theta[2] * (a - self.alpha_ref_deg) / 60.0)
        return f * lunar_lambert(m0, m, a, L=self.L(a))

    def parameters(self) -> dict:
        """The parameters by name (floats) with ``alpha_ref_deg`` and ``L`` at the reference."""
        vals = [float(v) for v in self.theta]
        out = dict(zip(self.NAMES, vals))
        out["alpha_ref_deg"] = self.alpha_ref_deg
        out["L_at_alpha_ref"] = float(self.L(np.float64(self.alpha_ref_deg)))
        return out


def photometric_angles(normal, sun, view):
    """``(mu0, mu, alpha_deg)`` from unit normal, sun and view vectors ``(..., 3)``.

    ``mu0 = n . s``, ``mu = n . v`` (not clamped) and the phase angle
    ``alpha = atan2(|s x v|, s . v)`` in degrees, in [0, 180]. ``sun`` points from the surface
    toward the Sun, ``view`` from the surface toward the camera; all three should be unit
    vectors (they are not renormalised). The ``atan2`` form is exact at zero phase and its
    gradient stays finite there (the cross-product norm is floored before its square root).
    """
    xp, n, s, v = _prep(normal, sun, view)
    mu0 = (n * s).sum(-1)
    mu = (n * v).sum(-1)
    cos_a = (s * v).sum(-1)
    if xp is np:
        cross = np.cross(s, v)
    else:
        s_b, v_b = xp.broadcast_tensors(s, v)
        cross = xp.linalg.cross(s_b, v_b, dim=-1)
    sin_sq = (cross * cross).sum(-1)
    sin_a = xp.sqrt(_clamp(sin_sq, xp, 1e-30))
    sin_a = _where(sin_sq > 1e-30, sin_a, xp.zeros_like(sin_a), xp)
    alpha = xp.atan2(sin_a, cos_a) if xp is not np else np.arctan2(sin_a, cos_a)
    return mu0, mu, alpha * (180.0 / math.pi)
