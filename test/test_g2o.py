"""Tests of the g2o / TORO reader and writer."""

from pathlib import Path

import numpy as np
import pytest

from posegraph_ros import se2
from posegraph_ros.g2o import G2OFormatError, read_graph, write_g2o
from posegraph_ros.graph import FactorKind

DATA = Path(__file__).parent / "data"

# (poses, edges, sequential edges, loop closures, has VERTEX lines) from the datasets README.
README_COUNTS = {
    "intel": (1728, 2512, 1727, 785, True),
    "mit": (808, 827, 807, 20, True),
    "m3500": (3500, 5453, 3499, 1954, True),
    "csail": (1045, 1172, 1044, 128, False),
}


def _chi2(graph) -> float:
    rel = graph.relative_mask()
    i, j = graph.factor_i[rel], graph.factor_j[rel]
    poses = graph.poses_xyt
    e = se2.edge_error(poses[i], poses[j], graph.factor_z_xyt[rel])
    return float(np.einsum("ka,kab,kb->", e, graph.factor_info[rel], e))


@pytest.mark.parametrize("name", sorted(README_COUNTS))
def test_datasets_parse_with_readme_counts(name):
    n_poses, n_edges, n_seq, n_loops, has_vertices = README_COUNTS[name]
    data = read_graph(DATA / "graphs" / f"{name}.g2o")
    g = data.graph
    assert g.num_poses == n_poses
    assert g.num_factors == n_edges
    assert int((g.factor_kind == FactorKind.ODOMETRY).sum()) == n_seq
    assert int((g.factor_kind == FactorKind.LOOP).sum()) == n_loops
    assert data.has_vertices is has_vertices
    assert data.fmt == "g2o"
    np.testing.assert_array_equal(data.ids, np.arange(n_poses))
    info = g.factor_info
    np.testing.assert_array_equal(info, np.transpose(info, (0, 2, 1)))
    assert np.linalg.eigvalsh(info)[:, 0].min() > 0


def test_round_trip_is_exact(tmp_path):
    first = read_graph(DATA / "graphs" / "intel.g2o").graph
    out = tmp_path / "intel_rt.g2o"
    write_g2o(out, first)
    second = read_graph(out).graph
    np.testing.assert_array_equal(second.poses_xyt, first.poses_xyt)
    np.testing.assert_array_equal(second.factor_i, first.factor_i)
    np.testing.assert_array_equal(second.factor_j, first.factor_j)
    np.testing.assert_array_equal(second.factor_z_xyt, first.factor_z_xyt)
    np.testing.assert_array_equal(second.factor_info, first.factor_info)
    np.testing.assert_array_equal(second.factor_kind, first.factor_kind)


def test_csail_without_vertices_is_initialized_by_chaining_odometry():
    data = read_graph(DATA / "graphs" / "csail.g2o")
    g = data.graph
    np.testing.assert_array_equal(g.poses_xyt[0], [0.0, 0.0, 0.0])
    odo = np.flatnonzero(g.factor_kind == FactorKind.ODOMETRY)
    # Chaining satisfies every odometry edge exactly (up to rounding).
    e = se2.edge_error(
        g.poses_xyt[g.factor_i[odo]], g.poses_xyt[g.factor_j[odo]], g.factor_z_xyt[odo]
    )
    assert np.abs(e).max() < 1e-9


def test_wrong_field_count_names_file_and_line(tmp_path):
    bad = tmp_path / "x.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\n# c\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0\n")
    with pytest.raises(G2OFormatError, match=r"x\.g2o:4: EDGE_SE2 expects 12 fields, got 11"):
        read_graph(bad)
