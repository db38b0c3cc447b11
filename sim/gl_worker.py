"""The GL worker process: ``python -m sim.gl_worker``, started by :class:`sim.gl.Rasterizer`.

Reads pickled requests from stdin, answers pickled ``("ok", result)`` / ``("err", message)`` on
the original stdout (fd 1 is pointed at stderr, so nothing else can write into the protocol).
Requests: ``("mesh", verts, faces, half_board) -> key``, ``("drop", key)``,
``("camera_depth", key, K, R, C, w, h)``, ``("ortho_depth", key, d, px_mm, extent_mm)``,
``("quit",)``. The worker leaves with ``os._exit`` and never tears EGL down (the process ends).
"""

from __future__ import annotations

import os
import pickle
import sys


def main() -> None:
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    inp = sys.stdin.buffer
    from btfrig.sim.gl import GLScene

    scenes: dict[int, GLScene] = {}
    next_key = 0
    while True:
        try:
            msg = pickle.load(inp)
        except (EOFError, pickle.UnpicklingError):
            break
        op, args = msg[0], msg[1:]
        if op == "quit":
            break
        try:
            if op == "mesh":
                next_key += 1
                scenes[next_key] = GLScene(*args)
                res = next_key
            elif op == "drop":
                scenes.pop(args[0], None)
                res = None
            elif op in ("camera_depth", "ortho_depth"):
                res = getattr(scenes[args[0]], op)(*args[1:])
            else:
                raise ValueError(f"unknown request {op!r}")
            reply = ("ok", res)
        except Exception as exc:  # noqa: BLE001 - reported to the parent
            reply = ("err", f"{type(exc).__name__}: {exc}")
        pickle.dump(reply, out, protocol=pickle.HIGHEST_PROTOCOL)
        out.flush()
    out.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
