"""PCA RF: reflectance field factorisation, one PCA per view (Sattler et al.; [FH09] sec. 4.2.1).

For every view v the n_i images of the reflectance field R_v are the rows of a matrix A_v
(n_i x 3 n_r n_c, RGB stacked per texel); after removing the mean image mu_v the k leading right
singular vectors are the eigenimages E_{v,k} and the projections the weights alpha_{v,k}(i):

    R_v(r, i) ~ sum_{k=1}^{n_c} alpha_{v,k}(i) E_{v,k}(r) + mu_v(r)          ([FH09] eq. 5)

Stored per view: k eigenimages and the mean (s n_r n_c (k + 1) values) and the n_i x k weights,
i.e. exactly (s n_r n_c (k+1) + k n_i) n_v float32 values (Table 6). The thin SVD of the
centred n_i x 3 n_r n_c matrix is computed exactly without forming a covariance (QR of the
long side, then the small n_i x n_i SVD; :func:`models.linalg.exact_svd`).

``k`` larger than n_i is reduced to n_i (a reflectance field has at most n_i - 1 non-trivial
components; components beyond the rank have zero weight and reconstruct exactly); the requested
and effective values are both recorded.
"""

from __future__ import annotations

import numpy as np
from btfrig.models.base import BTFModel, ModelError, check_btf, check_dirs, make_aux, read_model_folder
from btfrig.models.linalg import exact_svd

METHOD = "pca-rf"


class PCARFModel(BTFModel):
    method = METHOD
    equation = "[FH09] eq. 5"

    def evaluate(self, view_index: int, light_index: int) -> np.ndarray:
        v, i = self._check_index(view_index, light_index)
        _, _, h, w = self.shape
        e = self.arrays["eigenimages"][v]          # (k, P)
        img = self.arrays["weights"][v, i] @ e + self.arrays["mean"][v]
        return img.reshape(h, w, 3).astype(np.float32, copy=False)

    def reconstruct_view(self, view_index: int) -> np.ndarray:
        nv, nl, h, w = self.shape
        v = int(view_index)
        out = self.arrays["weights"][v] @ self.arrays["eigenimages"][v] + self.arrays["mean"][v]
        return out.reshape(nl, h, w, 3).astype(np.float32, copy=False)


def fit(btf: np.ndarray, n_components: int, view_dirs=None, light_dirs=None) -> PCARFModel:
    """Fit eq. 5 per view. ``btf`` (n_views, n_lights, H, W, 3); returns a :class:`PCARFModel`."""
    btf = check_btf(btf)
    nv, nl, h, w, _ = btf.shape
    view_dirs = check_dirs(view_dirs, nv, "view")
    light_dirs = check_dirs(light_dirs, nl, "light")
    k_req = int(n_components)
    if k_req < 1:
        raise ModelError(f"pca-rf: n_components must be >= 1, got {n_components}")
    p = h * w * 3
    k = min(k_req, nl, p)
    eig = np.zeros((nv, k, p), dtype=np.float32)
    wts = np.zeros((nv, nl, k), dtype=np.float32)
    mean = np.empty((nv, p), dtype=np.float32)
    energy = np.empty(nv)
    for v in range(nv):
        a = btf[v].reshape(nl, p).astype(np.float64)
        mu = a.mean(axis=0)
        x = a - mu
        u, s, vt = exact_svd(x, min(nl, p))
        kk = min(k, len(s))
        eig[v, :kk] = vt[:kk]
        wts[v, :, :kk] = u[:, :kk] * s[:kk]
        mean[v] = mu
        tot = float(np.sum(s ** 2))
        energy[v] = float(np.sum(s[:kk] ** 2)) / tot if tot > 0 else 1.0
    meta = {"shape": [nv, nl, h, w], "n_components": k, "n_components_requested": k_req,
            "report": {"captured_energy_min": float(energy.min()), "captured_energy_mean": float(energy.mean())}}
    return PCARFModel({"eigenimages": eig, "weights": wts, "mean": mean}, meta, make_aux(view_dirs, light_dirs))


def load(directory) -> PCARFModel:
    doc, arrays, aux = read_model_folder(directory)
    if doc["method"] != METHOD:
        raise ModelError(f"{directory}: model method is {doc['method']!r}, not {METHOD!r}")
    return PCARFModel(arrays, doc["meta"], aux)
