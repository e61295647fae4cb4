"""Building blocks of the ``surface`` model (:mod:`lunar_satnerf.models.surface`).

* :mod:`.heightfield`: the height field ``z = h(x, y)`` (multi-resolution cubic B-spline) and the
  albedo feature grid with its tiny MLP;
* :mod:`.density`: the NeuS-style logistic S-density of ``z - h`` and near-surface sampling;
* :mod:`.shading`: normals, photometric angles, the explicit radiance;
* :mod:`.visibility`: sun visibility by marching the height field, finite solar disc;
* :mod:`.ambient`: one bounce of light scattered by the terrain;
* :mod:`.anchors`: LOLA and tie-point height anchors and their robust loss.
"""
