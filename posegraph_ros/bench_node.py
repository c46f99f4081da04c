"""``python -m posegraph_ros.bench_node`` runs :mod:`posegraph_ros.bench.node`."""

from posegraph_ros.bench.node import main

if __name__ == "__main__":
    raise SystemExit(main())
