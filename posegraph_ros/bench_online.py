"""``python -m posegraph_ros.bench_online`` runs :mod:`posegraph_ros.bench.online`."""

from posegraph_ros.bench.online import main

if __name__ == "__main__":
    raise SystemExit(main())
