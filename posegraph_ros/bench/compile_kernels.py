"""Compile the incremental solver's numba kernels once, at install time (``make install``).

numba keeps each kernel's machine code on disk next to its module (``cache=True``), but only
after a first call has compiled it: without this step the first replay or node start after an
install spent 10-15 s compiling (the bundled TurtleBot bag: 14.8 s against 1.0 s once
compiled, and the demo printed 191 msg/s). A small simulated stream through the back end, tick by
tick as the node's timer runs it, calls every kernel a tick, an estimate and a final solve use.

Run as ``python -m posegraph_ros.bench.compile_kernels``; prints one line.
"""

from __future__ import annotations

import sys
import time

# A stream long enough for closures, rebuilds and compactions, short enough to take no time
# once compiled.
_POSES = 400
_PER_TICK = 10


def compile_all() -> float:
    """Stream a small simulated graph through a Backend; the seconds it took."""
    from posegraph_ros.backend.backend import Backend
    from posegraph_ros.backend.config import Config
    from posegraph_ros.bench.online import feed, stream_from_graph
    from posegraph_ros.offline.simulate import simulate_manhattan

    start = time.perf_counter()
    stream = stream_from_graph("compile", simulate_manhattan(_POSES, seed=0).to_graph())
    for kernel in ("none", "cauchy"):  # the robust path linearizes through its own branch
        backend = Backend(
            Config.from_dict(
                {
                    "min_translation_m": 0.0,
                    "min_rotation_rad": 0.0,
                    "optimize_on_loop_closure": False,
                    "covariance_mode": "message",
                    "robust_kernel": kernel,
                }
            )
        )
        n = stream.stamps_ns.shape[0]
        for lo in range(0, n, _PER_TICK):
            feed(backend, stream, lo, min(lo + _PER_TICK, n))
            backend.optimize(skip_if_settled=True)
            backend.estimate()
        backend.optimize()
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    """Compile the kernels; 0 when done."""
    del argv
    seconds = compile_all()
    print(f"posegraph_ros: numba kernels compiled and cached ({seconds:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
