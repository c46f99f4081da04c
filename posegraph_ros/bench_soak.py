"""``python -m posegraph_ros.bench_soak`` runs :mod:`posegraph_ros.bench.soak`."""

from posegraph_ros.bench.soak import main

if __name__ == "__main__":
    raise SystemExit(main())
