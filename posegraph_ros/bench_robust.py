"""``python -m posegraph_ros.bench_robust`` runs :mod:`posegraph_ros.bench.robust`."""

from posegraph_ros.bench.robust import main

if __name__ == "__main__":
    raise SystemExit(main())
