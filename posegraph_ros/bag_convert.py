"""``python -m posegraph_ros.bag_convert`` runs :mod:`posegraph_ros.offline.bag_convert`."""

from posegraph_ros.offline.bag_convert import main

if __name__ == "__main__":
    raise SystemExit(main())
