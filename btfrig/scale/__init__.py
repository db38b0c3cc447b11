"""BTFs larger than memory: the streaming rechunk between the two btf.zarr layouts
(:mod:`btfrig.scale.rechunk`), Dask clients from ``--scheduler`` / ``--workers``
(:mod:`btfrig.scale.cluster`) and out-of-core model fits on dask.array (:mod:`btfrig.scale.fit`).

This is workflow layer: it reads btf.zarr and calls the per-block numerics of ``btfrig.models``,
which stay numpy/scipy only (docs/scale.md)."""
