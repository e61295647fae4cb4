"""Camera poses of near-orthographic frame cameras: an affine factorisation, refined by COLMAP.

Orbital frame cameras see the scene through a field of view of hundredths of a degree (the seed
paper's ring: 1200 px at a focal length of 2 055 674 px, 617 km up), so they are affine to a few
parts in 10^4. COLMAP's incremental mapper starts from one pair of views, whose relative pose two
affine views do not fix (the bas-relief ambiguity), and on that ring it converges to a distorted
ring (rotations 1-5 deg and centres tens of km off, at 1 px of reprojection error). Several affine
views together do fix the rotations, up to one mirror image (the Necker reversal), and this is
what :func:`affine_cameras` computes from the tracks seen in every view:

1. **Tracks**: COLMAP's verified matches (its database) joined into tracks; those seen exactly
   once in every image are the measurements.
2. **Factorisation** (Tomasi & Kanade 1992): the ``2F x P`` matrix of the tracks' pixels, each
   image's centroid removed, has rank 3 for affine cameras; its SVD gives motion ``M`` and shape
   ``S`` up to an invertible ``A``.
3. **Metric upgrade** for scaled orthographic cameras: the two rows ``m, n`` of each view in
   ``M A`` are orthogonal and of equal length; with ``L = A A^T`` these are linear in ``L``
   (``m^T L m - n^T L n = 0``, ``m^T L n = 0``, and ``m_1^T L m_1 = 1`` for the scale), solved
   by least squares; ``A`` is its Cholesky factor (a ``L`` that is not positive definite means the
   tracks are not affine views of a rigid scene: an error).
4. **Cameras**: each view's rows give its rotation (``r_3 = r_1 x r_2``), its scale ``s = f / Z``
   its distance ``Z``, and its centroid the translation: ``t = ((u - c_x) / s, (v - c_y) / s, f / s)``.
   Both mirror images are returned; :mod:`lunar_satnerf.poses` keeps the one whose cameras look at
   the site after registration.

The cameras then go to COLMAP: its point triangulator (``pycolmap.triangulate_points``) builds
every track's point from them and its bundle adjuster refines poses and points with the full
perspective model (intrinsics fixed).
"""

from __future__ import annotations

import numpy as np

from .errors import SatNerfError

__all__ = ["AffineError", "database_tracks", "complete_tracks", "factorise", "affine_cameras",
           "PAIR_ID_BASE"]

#: COLMAP's image pair id: ``id1 * PAIR_ID_BASE + id2`` with ``id1 < id2``
PAIR_ID_BASE = 2147483647

#: fewest tracks seen in every view that a factorisation is attempted from
MIN_COMPLETE_TRACKS = 8


class AffineError(SatNerfError):
    """The tracks do not give an affine reconstruction (too few complete tracks, not rigid)."""


def database_tracks(pc, db_path):
    """COLMAP's verified matches as tracks.

    Returns ``(image_ids, keypoints, tracks)``: the database's image ids (sorted), each image's
    keypoint pixels ``(N_i, 2)`` (COLMAP's convention: the top-left pixel's centre at (0.5, 0.5),
    as ours), and the tracks, each an ``(n, 2)`` int array of ``(image position, keypoint index)``
    (a track that holds two keypoints of one image is dropped: a false match joined it).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    db = pc.Database.open(str(db_path))
    try:
        ids = sorted(int(im.image_id) for im in db.read_all_images())
        keypoints = [np.asarray(db.read_keypoints(i), dtype=np.float64)[:, :2] for i in ids]
        pair_ids, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    pos = {i: k for k, i in enumerate(ids)}
    offset = np.concatenate([[0], np.cumsum([len(k) for k in keypoints])])
    a, b = [], []
    for pid, geometry in zip(pair_ids, geometries):
        m = np.asarray(geometry.inlier_matches, dtype=np.int64).reshape(-1, 2)
        i1, i2 = int(pid) // PAIR_ID_BASE, int(pid) % PAIR_ID_BASE
        a.append(offset[pos[i1]] + m[:, 0])
        b.append(offset[pos[i2]] + m[:, 1])
    n = int(offset[-1])
    if not a or n == 0:
        return ids, keypoints, []
    a, b = np.concatenate(a), np.concatenate(b)
    _, label = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
    image_of = np.repeat(np.arange(len(ids)), np.diff(offset))
    used = np.unique(np.concatenate([a, b]))
    order = used[np.argsort(label[used], kind="stable")]
    splits = np.flatnonzero(np.diff(label[order])) + 1
    tracks = []
    for members in np.split(order, splits):
        img = image_of[members]
        if len(np.unique(img)) == len(img):
            tracks.append(np.stack([img, members - offset[img]], axis=1))
    return ids, keypoints, tracks


def complete_tracks(keypoints, tracks) -> np.ndarray:
    """The measurement matrix ``(2F, P)`` of the tracks seen in all ``F`` images (rows ``2k, 2k+1``:
    image ``k``'s column and row pixel)."""
    f = len(keypoints)
    full = [t for t in tracks if len(t) == f]
    w = np.zeros((2 * f, len(full)))
    for j, t in enumerate(full):
        for img, kp in t:
            w[2 * img:2 * img + 2, j] = keypoints[img][kp]
    return w


def _symmetric_row(p, q) -> np.ndarray:
    """Coefficients of ``p^T L q`` in the six unknowns of a symmetric ``L``."""
    return np.array([p[0] * q[0], p[0] * q[1] + p[1] * q[0], p[0] * q[2] + p[2] * q[0], p[1] * q[1],
                     p[1] * q[2] + p[2] * q[1], p[2] * q[2]])


def factorise(w: np.ndarray):
    """Tomasi-Kanade with the scaled-orthographic metric upgrade (module docstring, steps 2-3).

    Returns ``(M, S, centroids)``: metric motion ``(2F, 3)``, shape ``(3, P)`` (centred) and each
    image's centroid ``(F, 2)``, with ``W ~ M S + centroids``.
    """
    f2, p = w.shape
    if p < MIN_COMPLETE_TRACKS or f2 < 6:
        raise AffineError(f"an affine reconstruction needs at least 3 images and {MIN_COMPLETE_TRACKS} tracks seen "
                          f"in all of them; found {f2 // 2} images and {p} such tracks: use overlapping views "
                          "under one Sun")
    centroids = w.mean(axis=1)
    u, s, vt = np.linalg.svd(w - centroids[:, None], full_matrices=False)
    m = u[:, :3] * np.sqrt(s[:3])
    shape = np.sqrt(s[:3])[:, None] * vt[:3]
    rows, rhs = [], []
    for k in range(f2 // 2):
        mk, nk = m[2 * k], m[2 * k + 1]
        rows += [_symmetric_row(mk, mk) - _symmetric_row(nk, nk), _symmetric_row(mk, nk)]
        rhs += [0.0, 0.0]
    rows.append(_symmetric_row(m[0], m[0]))
    rhs.append(1.0)
    l6 = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)[0]
    L = np.array([[l6[0], l6[1], l6[2]], [l6[1], l6[3], l6[4]], [l6[2], l6[4], l6[5]]])
    try:
        a = np.linalg.cholesky(L)
    except np.linalg.LinAlgError:
        raise AffineError("the tracks are not affine views of one rigid scene (the metric upgrade has no "
                          "positive-definite solution): too few, or wrong, matches") from None
    return m @ a, np.linalg.solve(a, shape), centroids.reshape(-1, 2)


def affine_cameras(motion: np.ndarray, centroids: np.ndarray, K: np.ndarray):
    """Both mirror-image camera sets ``[(R, t) per view]`` (world to camera, ``x_c = R X + t``) of a
    metric factorisation, for pinhole intrinsics ``K`` (one per view, ``(F, 3, 3)``)."""
    out = []
    for flip in (1.0, -1.0):
        mirror = np.diag([1.0, 1.0, flip])
        views = []
        for k in range(len(centroids)):
            r1, r2 = motion[2 * k] @ mirror, motion[2 * k + 1] @ mirror
            scale = 0.5 * (np.linalg.norm(r1) + np.linalg.norm(r2))
            r1 = r1 / np.linalg.norm(r1)
            r2 = r2 - r1 * (r1 @ r2)
            r2 = r2 / np.linalg.norm(r2)
            rot = np.stack([r1, r2, np.cross(r1, r2)])
            fx, fy, cx, cy = K[k][0, 0], K[k][1, 1], K[k][0, 2], K[k][1, 2]
            # s = f / Z: with square pixels the two rows' scales are fx / Z and fy / Z
            z = 0.5 * (fx + fy) / scale
            t = np.array([(centroids[k, 0] - cx) * z / fx, (centroids[k, 1] - cy) * z / fy, z])
            views.append((rot, t))
        out.append(views)
    return out
