"""``python -m posegraph_ros.bench_replay`` runs :mod:`posegraph_ros.bench.replay`."""

from posegraph_ros.bench.replay import main

if __name__ == "__main__":
    raise SystemExit(main())
