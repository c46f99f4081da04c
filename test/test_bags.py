"""bags.py: writing and reading rosbag2 MCAP bags without ROS."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

from posegraph_ros.backend import covariance as cv
from posegraph_ros.core import se2
from posegraph_ros.offline import bags

GRAPHS_DIR = Path(__file__).resolve().parent / "data" / "graphs"

T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000


def _random_covs(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 3, 3)) * 0.1
    return a @ a.transpose(0, 2, 1) + 1e-3 * np.eye(3)


def _write_small_bag(path: Path, rng: np.random.Generator) -> dict:
    n = 20
    stamps = T0_NS + PERIOD_NS * np.arange(n, dtype=np.int64)
    poses = rng.uniform(-5, 5, size=(n, 3))
    poses[:, 2] = se2.wrap_angle(poses[:, 2])
    covs = _random_covs(rng, n)
    loop_i, loop_j = stamps[[2, 5]], stamps[[15, 19]]
    loop_z = np.array([[1.0, -2.0, 0.5], [0.1, 0.2, -3.0]])
    loop_cov = _random_covs(rng, 2)
    with bags.BagWriter(path) as writer:
        bags.write_odometry(writer, "/odom", stamps, poses, covs)
        bags.write_loop_closures(
            writer, "/loop_closures", loop_i, loop_j, loop_z, loop_cov, log_times_ns=loop_j + 1000
        )
        writer.write("/clock", int(stamps[-1]), bags.clock_msg(int(stamps[-1])))
        writer.write(
            "/posegraph_node/path", int(stamps[-1]), bags.path_msg(int(stamps[-1]), stamps, poses)
        )
        tf = bags.transform_stamped_msg(int(stamps[-1]), [1.0, 2.0, 0.3])
        writer.write("/tf", int(stamps[-1]), bags.tf_message_msg([tf]))
    return {
        "stamps": stamps,
        "poses": poses,
        "covs": covs,
        "loop_i": loop_i,
        "loop_j": loop_j,
        "loop_z": loop_z,
        "loop_cov": loop_cov,
    }


@pytest.fixture
def small_bag(tmp_path: Path) -> tuple[Path, dict]:
    path = tmp_path / "small"
    return path, _write_small_bag(path, np.random.default_rng(7))


def test_bag_is_a_rosbag2_mcap_directory(small_bag):
    path, _ = small_bag
    assert (path / "metadata.yaml").is_file()
    assert len(list(path.glob("*.mcap"))) == 1


def test_pose_stream_round_trip(small_bag):
    path, data = small_bag
    stream = bags.read_pose_stream(path, "odom")
    np.testing.assert_array_equal(stream.stamps_ns, data["stamps"])
    np.testing.assert_array_equal(stream.log_times_ns, data["stamps"])
    np.testing.assert_allclose(stream.poses_xyt, data["poses"], atol=1e-12)
    np.testing.assert_array_equal(stream.covs_xyt, data["covs"])
    assert set(stream.frame_ids) == {"odom"} and set(stream.child_frame_ids) == {"base_link"}


def test_loop_closure_convention(small_bag):
    path, data = small_bag
    msgs = [m for m in bags.read_messages(path, ["/loop_closures"])]
    assert len(msgs) == 2
    for k, item in enumerate(msgs):
        m = item.msg
        stamp_j = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
        assert stamp_j == data["loop_j"][k]
        assert m.header.frame_id == str(data["loop_i"][k])
        assert m.child_frame_id == str(data["loop_j"][k])
        assert item.log_time_ns == data["loop_j"][k] + 1000
        q = m.pose.pose.orientation
        yaw = np.arctan2(2 * q.w * q.z, 1 - 2 * q.z * q.z)
        got = [m.pose.pose.position.x, m.pose.pose.position.y, yaw]
        np.testing.assert_allclose(got, data["loop_z"][k], atol=1e-12)
        cov = np.asarray(m.pose.covariance).reshape(6, 6)[np.ix_([0, 1, 5], [0, 1, 5])]
        np.testing.assert_array_equal(cov, data["loop_cov"][k])
        # Every non-planar entry stays zero.
        full = np.asarray(m.pose.covariance).reshape(6, 6).copy()
        full[np.ix_([0, 1, 5], [0, 1, 5])] = 0.0
        assert not full.any()


def test_read_messages_in_log_time_order(small_bag):
    path, _ = small_bag
    times = [m.log_time_ns for m in bags.read_messages(path)]
    assert times == sorted(times)
    assert len(times) == 20 + 2 + 3


def test_out_of_order_writes_are_read_sorted_and_ties_keep_write_order(tmp_path):
    path = tmp_path / "unordered"
    with bags.BagWriter(path) as writer:
        for k in [5, 3, 4, 1]:
            writer.write("/clock", T0_NS + k, bags.clock_msg(T0_NS + k))
        writer.write("/odom", T0_NS + 4, bags.odometry_msg(T0_NS + 4, [0, 0, 0]))
        writer.write(
            "/loop_closures", T0_NS + 4, bags.loop_closure_msg(T0_NS, T0_NS + 4, [0, 0, 0])
        )
    seen = [(m.log_time_ns - T0_NS, m.topic) for m in bags.read_messages(path)]
    assert seen == [
        (1, "/clock"),
        (3, "/clock"),
        (4, "/clock"),
        (4, "/odom"),
        (4, "/loop_closures"),
        (5, "/clock"),
    ]


def test_raw_read_gives_cdr_that_decodes_to_the_same_message(small_bag):
    path, data = small_bag
    raw = list(bags.read_messages(path, ["odom"], raw=True))
    assert all(isinstance(m.msg, bytes) for m in raw)
    decoded = bags.deserialize(raw[3].msg, bags.ODOMETRY)
    assert decoded.pose.pose.position.x == data["poses"][3, 0]


def test_anyreader_reads_every_topic(small_bag):
    path, _ = small_bag
    with AnyReader([path]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        types = {c.topic: c.msgtype for c in reader.connections}
        decoded = [reader.deserialize(d, c.msgtype) for c, _, d in reader.messages()]
    assert counts == {
        "/odom": 20,
        "/loop_closures": 2,
        "/clock": 1,
        "/posegraph_node/path": 1,
        "/tf": 1,
    }
    assert types["/tf"] == bags.TF_MESSAGE and types["/posegraph_node/path"] == bags.PATH
    assert len(decoded) == 25


def test_mcap_ros2_decodes_with_embedded_definitions_alone(small_bag):
    path, data = small_bag
    (mcap_file,) = path.glob("*.mcap")
    with open(mcap_file, "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        schemas = {s.name: s.encoding for s in reader.get_summary().schemas.values()}
        seen = {}
        for _, channel, message, ros_msg in reader.iter_decoded_messages():
            seen.setdefault(channel.topic, []).append((message.log_time, ros_msg))
    assert set(schemas.values()) == {"ros2msg"}
    assert "tf2_msgs/msg/TFMessage" in schemas
    xs = [m.pose.pose.position.x for _, m in seen["/odom"]]
    np.testing.assert_allclose(xs, data["poses"][:, 0], atol=1e-12)
    path_msg = seen["/posegraph_node/path"][0][1]
    assert len(path_msg.poses) == 20 and path_msg.header.frame_id == "map"
    assert seen["/tf"][0][1].transforms[0].child_frame_id == "odom"


def test_summary_counts_and_span(small_bag):
    path, data = small_bag
    summary = bags.bag_summary(path)
    assert summary.topics["/odom"].count == 20
    assert summary.topics["/odom"].msgtype == bags.ODOMETRY
    assert summary.start_ns == data["stamps"][0]
    assert summary.message_count == 25
    assert summary.topics["/odom"].rihs01.startswith("RIHS01_")


def test_writer_refuses_existing_path_and_conflicting_types(tmp_path):
    path = tmp_path / "bag"
    with bags.BagWriter(path) as writer:
        writer.add_topic("/odom", bags.ODOMETRY)
        writer.add_topic("/odom", bags.ODOMETRY)  # same type again is fine
        with pytest.raises(ValueError, match="already has type"):
            writer.add_topic("/odom", bags.PATH)
    with pytest.raises(Exception, match="exists"):
        bags.BagWriter(path)


def _writer_records(rng: np.random.Generator) -> list[tuple[str, int, bytes]]:
    """Messages of three topics spanning several 1 MiB chunks, some larger than a chunk."""
    out = []
    for k in range(400):
        topic = ("/a", "/b", "/c")[k % 3]
        size = int(rng.choice([7, 300, 60_000, 1_300_000], p=[0.3, 0.3, 0.38, 0.02]))
        out.append(
            (topic, T0_NS + 10 * k - 15 * (k % 4), rng.integers(0, 4, size, np.uint8).tobytes())
        )
    return out


def test_threaded_mcap_storage_writes_the_bytes_rosbags_writes(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin

    records = _writer_records(np.random.default_rng(4))
    topics = {"/a": bags.PATH, "/b": bags.DIAGNOSTIC_ARRAY, "/c": bags.TF_MESSAGE}
    reference = Writer(tmp_path / "ref" / "bag", version=9, storage_plugin=StoragePlugin.MCAP)
    reference.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with reference:
        conns = {
            t: reference.add_connection(t, m, typestore=bags.TYPESTORE) for t, m in topics.items()
        }
        for topic, t, data in records:
            reference.write(conns[topic], t, data)
    with bags.BagWriter(tmp_path / "ours" / "bag") as writer:
        writer.add_topics(topics)
        for topic, t, data in records:
            writer.write_raw(topic, t, data)
    # The same directory name: metadata.yaml, also embedded in the MCAP, names the file.
    ours, ref = tmp_path / "ours" / "bag", tmp_path / "ref" / "bag"
    data = (ours / "bag.mcap").read_bytes()
    assert len(data) > 3 * 2**20 // 10  # several chunks, compressed
    assert data == (ref / "bag.mcap").read_bytes()
    assert (ours / "metadata.yaml").read_text() == (ref / "metadata.yaml").read_text()
    with open(ours / "bag.mcap", "rb") as f:
        read = [
            (c.topic, m.log_time, m.data)
            for _, c, m in make_reader(f).iter_messages(log_time_order=False)
        ]
    assert read == records


def test_threaded_mcap_storage_raises_a_failed_chunk_write(tmp_path, monkeypatch):
    from posegraph_ros.offline import mcap_storage

    def failing(data):
        raise OSError("No space left on device")

    writer = bags.BagWriter(tmp_path / "bag").open()
    writer.add_topic("/a", bags.PATH)
    monkeypatch.setattr(writer._writer.storage, "_compress", failing)
    with pytest.raises(OSError, match="No space left on device"):
        for k in range(20):  # the error comes back at a later chunk or at close
            writer.write_raw("/a", T0_NS + k, bytes(mcap_storage.CHUNK_BYTES // 4))
        writer.close()
    # Closing afterwards reports the failure again, or is a no-op once closed; the bag
    # never gets a summary or metadata.yaml over its missing chunks.
    try:
        writer.close()
    except OSError as exc:
        assert "No space left on device" in str(exc)
    writer.close()
    assert not (tmp_path / "bag" / "metadata.yaml").exists()


def test_pose_priors_stream(tmp_path):
    path = tmp_path / "priors"
    poses = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, -3.1]])
    cov = np.tile(np.diag([0.1, 0.2, 0.3]), (2, 1, 1))
    with bags.BagWriter(path) as writer:
        bags.write_pose_stamped_covariances(writer, "/pose_priors", [T0_NS, T0_NS + 5], poses, cov)
    stream = bags.read_pose_stream(path, "/pose_priors")
    np.testing.assert_allclose(stream.poses_xyt, poses, atol=1e-12)
    np.testing.assert_array_equal(stream.covs_xyt, cov)
    assert stream.frame_ids == ["map", "map"] and stream.child_frame_ids == ["", ""]


# ------------------------------------------------------- covariance frames
def test_frame_i_covariance_weighs_the_g2o_residual_like_the_frame_i_noise():
    """A small pose error d of Xj, in frame i (Xi = identity), must cost d^T Sigma_z^-1 d."""
    rng = np.random.default_rng(3)
    z = np.column_stack([rng.uniform(-3, 3, (50, 2)), rng.uniform(-np.pi, np.pi, 50)])
    info = np.linalg.inv(_random_covs(rng, 50))
    cov_i = cv.covariance_from_information(info, z[:, 2])
    d = rng.normal(size=(50, 3)) * 1e-6
    e = se2.edge_error(np.zeros((50, 3)), z + d, z)
    chi2_residual = np.einsum("ni,nij,nj->n", e, info, e)
    chi2_frame_i = np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov_i), d)
    np.testing.assert_allclose(chi2_residual, chi2_frame_i, rtol=1e-4)
    back = cv.information_from_covariance(cov_i, z[:, 2])
    np.testing.assert_allclose(back, info, rtol=1e-9, atol=1e-9 * np.abs(info).max())


def test_isotropic_covariance_is_unchanged_by_the_frame_rotation():
    z = np.array([[1.0, 2.0, 1.2]])
    info = np.diag([4.0, 4.0, 9.0])[None]
    cov = cv.covariance_from_information(info, z[:, 2])
    np.testing.assert_allclose(cov[0], np.diag([0.25, 0.25, 1 / 9]), atol=1e-15)


def test_invert_measurements_matches_numeric_jacobian():
    rng = np.random.default_rng(5)
    z = np.column_stack([rng.uniform(-3, 3, (10, 2)), rng.uniform(-np.pi, np.pi, 10)])
    cov = _random_covs(rng, 10)
    z_inv, cov_inv = bags.invert_measurements(z, cov)
    np.testing.assert_allclose(se2.compose(z, z_inv), np.zeros((10, 3)), atol=1e-12)
    h = 1e-6
    for k in range(10):
        jac = np.zeros((3, 3))
        for c in range(3):
            step = np.zeros(3)
            step[c] = h
            diff = se2.inverse(z[k] + step) - se2.inverse(z[k] - step)
            diff[2] = se2.wrap_angle(diff[2])
            jac[:, c] = diff / (2 * h)
        np.testing.assert_allclose(cov_inv[k], jac @ cov[k] @ jac.T, rtol=1e-6, atol=1e-9)


# ------------------------------------------------------ graphs as streams
def _decode_graph(path: Path, stamps: np.ndarray):
    """Rebuild factors from a bag with the node's own decoders (msg_adapters)."""
    from msg_adapters.inputs import loop_closure_from_msg, odometry_from_msg

    odom = [odometry_from_msg(m.msg) for m in bags.read_messages(path, ["/odom"])]
    loops = [loop_closure_from_msg(m.msg) for m in bags.read_messages(path, ["/loop_closures"])]
    poses = np.array([o.pose_xyt for o in odom])
    np.testing.assert_array_equal([o.stamp_ns for o in odom], stamps)
    z_odom = se2.between(poses[:-1], poses[1:])
    info_odom = cv.information_from_covariance([o.cov_xyt for o in odom[1:]], z_odom[:, 2])
    index = {int(t): k for k, t in enumerate(stamps)}
    loop_ij = np.array([[index[lc.stamp_i_ns], index[lc.stamp_j_ns]] for lc in loops])
    z_loop = np.array([lc.z_xyt for lc in loops])
    info_loop = cv.information_from_covariance([lc.cov_xyt for lc in loops], z_loop[:, 2])
    return poses, z_odom, info_odom, loop_ij, z_loop, info_loop


def test_intel_graph_round_trips_through_a_bag(tmp_path, graphs_dir):
    from posegraph_ros.core.g2o import odometry_chain, read_graph

    graph = read_graph(graphs_dir / "intel.g2o").graph
    stamps = T0_NS + PERIOD_NS * np.arange(graph.num_poses, dtype=np.int64)
    streams = bags.graph_streams(
        stamps, graph.factor_i, graph.factor_j, graph.factor_z_xyt, graph.factor_info
    )
    path = tmp_path / "intel"
    with bags.BagWriter(path) as writer:
        bags.write_streams(writer, bags.graph_stream_list(streams))
    poses, z_odom, info_odom, loop_ij, z_loop, info_loop = _decode_graph(path, stamps)

    np.testing.assert_allclose(poses, odometry_chain(graph, np.zeros(3)), atol=1e-9)
    seq = graph.factor_j - graph.factor_i == 1
    assert int(seq.sum()) == graph.num_poses - 1  # intel: one edge per step
    scale = np.abs(graph.factor_info).max()
    np.testing.assert_allclose(z_odom, graph.factor_z_xyt[seq], atol=1e-9)
    np.testing.assert_allclose(info_odom, graph.factor_info[seq], rtol=1e-7, atol=1e-9 * scale)
    assert loop_ij.shape[0] == graph.num_factors - graph.num_poses + 1 == 785
    np.testing.assert_array_equal(loop_ij, np.column_stack([graph.factor_i, graph.factor_j])[~seq])
    np.testing.assert_allclose(z_loop, graph.factor_z_xyt[~seq], atol=1e-12)
    np.testing.assert_allclose(info_loop, graph.factor_info[~seq], rtol=1e-7, atol=1e-9 * scale)
    # Each closure is logged after the odometry of its newer pose, before the next one.
    items = list(bags.read_messages(path, raw=True))
    last_odom_index = -1
    for item in items:
        if item.topic == "/odom":
            last_odom_index += 1
        else:
            assert item.log_time_ns == stamps[last_odom_index] + 1_000_000


def test_backward_edges_become_forward_closures():
    stamps = T0_NS + PERIOD_NS * np.arange(4, dtype=np.int64)
    fi = np.array([0, 1, 2, 3])
    fj = np.array([1, 2, 3, 0])
    z = np.array([[1.0, 0, 0.5], [1.0, 0, 0.5], [1.0, 0, 0.5], [0.3, -0.2, 0.1]])
    info = np.tile(np.diag([100.0, 400.0, 900.0]), (4, 1, 1))
    streams = bags.graph_streams(stamps, fi, fj, z, info)
    assert streams.inverted.tolist() == [True]
    assert streams.loop_stamps_i_ns.tolist() == [stamps[0]]
    assert streams.loop_stamps_j_ns.tolist() == [stamps[3]]
    np.testing.assert_allclose(se2.compose(streams.loop_z_xyt[0], z[3]), np.zeros(3), atol=1e-12)


def test_broken_chain_is_refused():
    stamps = T0_NS + PERIOD_NS * np.arange(3, dtype=np.int64)
    with pytest.raises(ValueError, match="no edge between poses 1 and 2"):
        bags.graph_streams(stamps, [0, 0], [1, 2], np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)))


def test_simulation_bag(tmp_path):
    import json

    from posegraph_ros.offline.simulate import simulate_manhattan

    sim = simulate_manhattan(300, seed=1, false_fraction=0.5)
    n_false = int(sim.is_false.sum())
    n_true = int(sim.loop_mask.sum()) - n_false
    assert n_false > 2 and n_true > 4
    path = bags.write_simulation_bag(sim, tmp_path / "sim", rate_hz=10.0, false_fraction=0.25)
    stamps = sim.stamps_ns[0] + 100_000_000 * np.arange(300, dtype=np.int64)
    poses, z_odom, _, loop_ij, _, _ = _decode_graph(path, stamps)
    odom = sim.factor_kind == 0
    np.testing.assert_allclose(z_odom, sim.factor_z_xyt[odom], atol=1e-9)
    np.testing.assert_allclose(poses, sim.poses_init_xyt, atol=1e-9)
    wanted_false = round(0.25 * n_true)
    assert loop_ij.shape[0] == n_true + wanted_false
    gt = bags.read_pose_stream(path, "/ground_truth")
    np.testing.assert_array_equal(gt.stamps_ns, stamps)
    np.testing.assert_allclose(gt.poses_xyt, sim.poses_gt_xyt, atol=1e-12)
    assert set(gt.frame_ids) == {"map"}
    custom = bags.bag_summary(path).custom_data
    false_pairs = json.loads(custom["posegraph_ros.false_loop_closures"])
    assert len(false_pairs) == wanted_false
    false_ij = {(int(sim.factor_i[k]), int(sim.factor_j[k])) for k in np.flatnonzero(sim.is_false)}
    index = {int(t): k for k, t in enumerate(stamps)}
    assert {(index[a], index[b]) for a, b in false_pairs} <= false_ij
    assert json.loads(custom["posegraph_ros.simulation"])["num_poses"] == 300
    with pytest.raises(ValueError, match="needs"):
        bags.write_simulation_bag(sim, tmp_path / "too_many", false_fraction=5.0)


# ------------------------------------------------- conversion, bundled bags
BAGS_DIR = Path(__file__).resolve().parent.parent / "bags"
BUNDLED = ["intel", "m3500", "jackal", "turtlebot", "ardrone", "simulated", "live_sim"]


def _topic_rows(readme: str) -> dict[str, int]:
    rows = {}
    for line in readme.splitlines():
        parts = [p.strip() for p in line.strip().strip("|").split("|")]
        if len(parts) == 3 and parts[0].startswith("`/"):
            rows[parts[0].strip("`")] = int(parts[2])
    return rows


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_bag_matches_its_readme(name):
    bag = BAGS_DIR / name
    summary = bags.bag_summary(bag)
    readme = (bag / "README.md").read_text()
    assert _topic_rows(readme) == {t: i.count for t, i in summary.topics.items()}
    assert "## Expected result" in readme and "python -m posegraph_ros.bag_convert" in readme


def test_bundled_bags_stay_small():
    total = sum(f.stat().st_size for f in BAGS_DIR.rglob("*") if f.is_file())
    assert total < 20 * 1024 * 1024


# Regenerated bags are compared by decoded value, never byte for byte: the covariance
# frame change T Omega^-1 T^T goes through LAPACK/BLAS and numpy's SIMD kernels, whose
# rounding differs by processor (measured: one to two units in the last place, 4e-16 of
# the matrix's largest entry, between AVX-512 and SSE4.2 kernels here; 1.5e-14 reported on
# an AMD EPYC). Tolerances: each covariance element within 1e-12 of its matrix's largest
# entry, every float scalar (positions in m, quaternion components) within 1e-9: far above
# rounding, far below the six significant digits the g2o files give.
REGEN_COV_REL_TOL = 1e-12
REGEN_ABS_TOL = 1e-9


def _regenerate(name: str, out: Path) -> None:
    """The bag as ``bag_convert all`` makes it (same functions, same arguments)."""
    from posegraph_ros.offline.bag_convert import convert_g2o, convert_simulation

    if name == "simulated":
        convert_simulation(out)
    else:
        convert_g2o(GRAPHS_DIR / f"{name}.g2o", out)


@pytest.mark.reproducibility
@pytest.mark.parametrize("name", ["intel", "m3500", "simulated"])
def test_bundled_bag_is_reproducible(tmp_path, name):
    from msg_compare import assert_messages_match

    out = tmp_path / name
    _regenerate(name, out)
    fresh = list(bags.read_messages(out, raw=True))
    bundled = list(bags.read_messages(BAGS_DIR / name, raw=True))
    assert [(m.topic, m.msgtype, m.log_time_ns) for m in fresh] == [
        (m.topic, m.msgtype, m.log_time_ns) for m in bundled
    ]
    for k, (a, b) in enumerate(zip(fresh, bundled, strict=True)):
        assert_messages_match(
            bags.deserialize(a.msg, a.msgtype),
            bags.deserialize(b.msg, b.msgtype),
            abs_tol=REGEN_ABS_TOL,
            array_rel_tol=REGEN_COV_REL_TOL,
            where=f"{name} message {k} ({a.topic})",
        )
    assert bags.bag_summary(out).custom_data == bags.bag_summary(BAGS_DIR / name).custom_data


@pytest.mark.reproducibility
def test_intel_bag_through_the_back_end_gives_the_batch_optimum(graphs_dir):
    from posegraph_ros.core.g2o import read_graph
    from posegraph_ros.core.solver import Solver, factor_chi2
    from posegraph_ros.offline.bag_convert import check_bag

    params = {
        "min_translation_m": "0",
        "min_rotation_rad": "0",
        "max_interval_sec": "0",
        "covariance_mode": "message",
        "optimize_on_loop_closure": "false",
        "optimize_period_sec": "100000",
    }
    result = check_bag(BAGS_DIR / "intel", params=params)
    graph = read_graph(graphs_dir / "intel.g2o").graph
    graph.set_fixed([0])
    batch = Solver().solve(graph, initial_xyt=graph.poses_xyt.copy())
    optimum = float(factor_chi2(graph, batch.poses_xyt).sum())
    assert result["poses"] == 1728 and result["loop_factors"] == 785
    assert result["rejected"] == {} and result["undecodable_messages"] == 0
    assert result["chi2"] == pytest.approx(optimum, rel=1e-6)


@pytest.mark.reproducibility
def test_zero_pose_ardrone_bag_is_dropped_without_crashing():
    from posegraph_ros.offline.bag_convert import check_bag

    result = check_bag(BAGS_DIR / "ardrone", odom_topic="/ardrone/odometry/raw")
    assert result["poses"] == 0
    assert result["undecodable_messages"] == bags.bag_summary(BAGS_DIR / "ardrone").message_count


def test_find_revisits_pairs_and_covariance():
    from posegraph_ros.offline.bag_convert import find_revisits, relative_pose_covariance

    s = 1_000_000_000
    stamps = np.array([0, 5, 25, 30, 50], dtype=np.int64) * s
    poses = np.array(
        [[0.0, 0.0, 0.0], [5.0, 0.0, 1.0], [0.3, 0.2, 2.0], [5.0, 0.5, 0.0], [0.1, 0.0, -1.0]]
    )
    covs = np.tile(np.diag([0.01, 0.02, 0.03]), (5, 1, 1))
    every = find_revisits(
        stamps, poses, covs, min_gap_ns=20 * s, max_distance_m=1.0, nearest_only=False
    )
    assert list(zip(every.index_i.tolist(), every.index_j.tolist(), strict=True)) == [
        (0, 2),
        (1, 3),
        (0, 4),
        (2, 4),
    ]
    nearest = find_revisits(stamps, poses, covs, min_gap_ns=20 * s, max_distance_m=1.0)
    assert list(zip(nearest.index_i.tolist(), nearest.index_j.tolist(), strict=True)) == [
        (0, 2),
        (1, 3),
        (0, 4),
    ]
    np.testing.assert_allclose(nearest.z_xyt, se2.between(poses[[0, 1, 0]], poses[[2, 3, 4]]))
    windowed = find_revisits(
        stamps, poses, covs, min_gap_ns=20 * s, max_distance_m=1.0, window_ns=(1, 60 * s)
    )
    assert windowed.index_i.tolist() == [1, 2] and windowed.index_j.tolist() == [3, 4]
    # First-order covariance against a numeric Jacobian of between().
    rng = np.random.default_rng(2)
    a, b = rng.uniform(-2, 2, 3), rng.uniform(-2, 2, 3)
    ca, cb = _random_covs(rng, 2)
    h = 1e-6
    jac_a, jac_b = np.zeros((3, 3)), np.zeros((3, 3))
    for c in range(3):
        step = np.zeros(3)
        step[c] = h
        jac_a[:, c] = (se2.between(a + step, b) - se2.between(a - step, b)) / (2 * h)
        jac_b[:, c] = (se2.between(a, b + step) - se2.between(a, b - step)) / (2 * h)
    expected = jac_a @ ca @ jac_a.T + jac_b @ cb @ jac_b.T
    got = relative_pose_covariance(a[None], b[None], ca[None], cb[None])[0]
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-10)


def test_raw_copy_keeps_bytes_and_retimes_to_stamps(tmp_path):
    from posegraph_ros.offline.bag_convert import convert_jackal

    src = tmp_path / "src"
    stamps = np.array([50, 10, 30], dtype=np.int64) * 1_000_000
    with bags.BagWriter(src) as writer:
        for k, stamp in enumerate(stamps.tolist()):
            msg = bags.odometry_msg(stamp, [k, 0, 0])
            writer.write("/jackal_velocity_controller/odom", 1_000_000_000 + k, msg)
        writer.write("/imu/data", 1_000_000_000, bags.clock_msg(0))
    out = tmp_path / "out"
    assert convert_jackal(src, out) == 3
    copied = list(bags.read_messages(out, raw=True))
    assert [m.log_time_ns for m in copied] == sorted(stamps.tolist())
    original = {
        m.msg for m in bags.read_messages(src, ["/jackal_velocity_controller/odom"], raw=True)
    }
    assert {m.msg for m in copied} == original
    assert {m.topic for m in copied} == {"/jackal_velocity_controller/odom"}


@pytest.mark.reproducibility
def test_live_bag_inputs_replayed_offline_give_the_recorded_path():
    from posegraph_ros.offline.bag_convert import check_bag

    bag = BAGS_DIR / "live_sim"
    repo = BAGS_DIR.parent
    result = check_bag(
        bag, params={"robust_kernel": "cauchy"}, params_file=repo / "config" / "posegraph.yaml"
    )
    last = [m.msg for m in bags.read_messages(bag, ["/posegraph_node/path"])][-1]
    stamps = [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in last.poses]
    q = np.array([[p.pose.orientation.z, p.pose.orientation.w] for p in last.poses])
    live = np.column_stack(
        [
            [p.pose.position.x for p in last.poses],
            [p.pose.position.y for p in last.poses],
            2 * np.arctan2(q[:, 0], q[:, 1]),
        ]
    )
    assert stamps == result["path_stamps_ns"]
    offline = np.array(result["path_xyt"])
    np.testing.assert_allclose(live[:, :2], offline[:, :2], atol=1e-3)
    np.testing.assert_allclose(se2.wrap_angle(live[:, 2] - offline[:, 2]), 0.0, atol=1e-3)
    assert result["ate_rmse_m"] < 0.25 * result["odometry_ate_rmse_m"]


def test_bag_messages_serialize_like_the_nodes_rclpy_messages() -> None:
    """The bag builders and the node's publishers give the same messages (one implementation).

    Compared decoded, field by field and exactly (same process, same inputs): rclpy's
    serializer leaves the CDR alignment padding uninitialised, so its bytes are not data.
    """
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from msg_compare import assert_messages_match
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message

    import msg_adapters as ma

    def same(bag_msg, rclpy_msg, msgtype: str) -> None:
        ours, theirs = bags.serialize(bag_msg), serialize_message(rclpy_msg)
        assert len(ours) == len(theirs), msgtype  # padding changes values, not lengths
        assert_messages_match(bags.deserialize(theirs, msgtype), bag_msg, where=msgtype)
        assert_messages_match(rclpy_msg, bags.deserialize(ours, msgtype), where=msgtype)

    cov = np.array([[0.02, 0.003, 0.001], [0.003, 0.04, -0.002], [0.001, -0.002, 0.01]])
    stamp, pose, twist = 1_700_000_000_123_456_789, [1.5, -2.0, 2.9], [0.4, 0.0, -0.2]
    odom = ma.build_odometry(Odometry, stamp, "odom", "base_link", pose, cov, twist)
    assert (odom.twist.twist.linear.x, odom.twist.twist.angular.z) == (twist[0], twist[2])
    same(bags.odometry_msg(stamp, pose, cov, twist_xyt=twist), odom, bags.ODOMETRY)
    loop = ma.loop_closure_to_msg(Odometry, stamp - 10**9, stamp, pose, cov)
    same(bags.loop_closure_msg(stamp - 10**9, stamp, pose, cov), loop, bags.ODOMETRY)
    prior = ma.build_pose_with_covariance(PoseWithCovarianceStamped, stamp, "map", pose, cov)
    same(
        bags.pose_with_covariance_stamped_msg(stamp, pose, cov),
        prior,
        bags.POSE_WITH_COVARIANCE_STAMPED,
    )
    stamps = stamp + 10**8 * np.arange(3)
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.3], [2.0, 1.0, -3.1]])
    path = bags.path_msg(stamp + 5, stamps, poses)
    assert (path.header.stamp.sec, path.header.stamp.nanosec) == divmod(stamp + 5, 10**9)
    # Both encoders below are ours and write zero padding: their bytes may be compared.
    raw = ma.encode_path_cdr("map", stamps, poses, header_stamp_ns=stamp + 5)
    assert bags.serialize(path) == raw


def test_check_runs_the_nodes_frame_and_quaternion_checks(tmp_path):
    """``bag_convert check`` drops what the node drops: frames and quaternions are checked."""
    from posegraph_ros.offline.bag_convert import check_bag

    bag = tmp_path / "frames"
    with bags.BagWriter(bag) as writer:
        for k in range(10):
            stamp = 1_000_000_000 * (k + 1)
            frame, child = ("map", "base_link") if k in (3, 4) else ("odom", "base_link")
            if k == 6:
                child = "laser"
            msg = bags.odometry_msg(
                stamp, [0.5 * k, 0.0, 0.0], frame_id=frame, child_frame_id=child
            )
            if k == 8:
                q = msg.pose.pose.orientation
                q.z, q.w = 0.0, 0.9  # |q| = 0.9: beyond quaternion_norm_tolerance
            writer.write("/odom", stamp, msg)
    result = check_bag(bag)
    assert result["rejected"] == {
        "odometry": {"wrong_frame": 2, "wrong_child_frame": 1, "non_unit_quaternion": 1}
    }
    assert result["undecodable_messages"] == 0
