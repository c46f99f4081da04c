"""Every parameter of the back end and the node: two frozen dataclasses and their union.

:class:`BackendConfig` holds what the back end reads (frames, checks,
keyframes, covariances, solving, persistence); :class:`NodeConfig` what only
the node reads (topics, QoS, /tf timing, ``autostart``, the thread switch interval);
:class:`Config` is both, the flat set of ROS parameters. Each field carries
its ROS parameter metadata (description, numeric range or string choices,
read-only flag) so the node can declare parameters with
descriptors straight from :meth:`Config.parameter_specs`, and the same checks
run when a configuration is built from a dict or a ROS 2 parameter file.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import yaml

from posegraph_ros.backend.prior_frames import parse_prior_frames

NODE_NAME = "posegraph_node"

# Parameters every rclpy node may carry; a parameter file may set them for our node.
_ROS_STANDARD_PARAMS = ("use_sim_time", "start_type_description_service")


class ConfigError(ValueError):
    """An invalid parameter value or file; the message names the parameter."""


@dataclass(frozen=True)
class ParamSpec:
    """ROS parameter descriptor data of one Config field.

    Attributes:
        name: flat parameter name.
        default: default value; its Python type fixes the ROS parameter type.
        description: one-line description with units.
        min: inclusive lower bound for numbers, else None.
        max: inclusive upper bound for numbers, else None.
        choices: allowed strings, else None.
        read_only: True when the value may only be set at start-up.
        item_type: element type (float or str) of an array parameter, else None.
        lengths: allowed lengths of an array parameter, else None.
    """

    name: str
    default: Any
    description: str
    min: float | int | None = None
    max: float | int | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False
    item_type: type | None = None
    lengths: tuple[int, ...] | None = None


def _param(
    default: Any,
    description: str,
    *,
    min: float | None = None,
    max: float | None = None,
    choices: tuple[str, ...] | None = None,
    read_only: bool = False,
    item_type: type | None = None,
    lengths: tuple[int, ...] | None = None,
) -> Any:
    """Dataclass field with parameter metadata.

    An array parameter has a tuple default and ``item_type`` (float or str);
    ``min``/``max`` then bound every element and ``lengths`` the length.
    """
    meta = {
        "description": description,
        "min": min,
        "max": max,
        "choices": choices,
        "read_only": read_only,
        "item_type": item_type,
        "lengths": lengths,
    }
    return field(default=default, metadata=meta)


_BIG = 1.0e9  # upper bound for "practically unbounded" numeric parameters


class _Parameters:
    """Loaders and checks shared by the parameter dataclasses (fields carry ``_param`` metadata)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            # Direct construction may pass an int for a float field: store the float.
            object.__setattr__(self, f.name, _coerce(f, getattr(self, f.name)))
            _check_value(f, getattr(self, f.name))

    # ------------------------------------------------------------------ loaders
    @classmethod
    def parameter_specs(cls) -> list[ParamSpec]:
        """Descriptors of every parameter, in declaration order."""
        return [
            ParamSpec(
                name=f.name,
                default=f.default,
                description=f.metadata["description"],
                min=f.metadata["min"],
                max=f.metadata["max"],
                choices=f.metadata["choices"],
                read_only=f.metadata["read_only"],
                item_type=f.metadata["item_type"],
                lengths=f.metadata["lengths"],
            )
            for f in dataclasses.fields(cls)
        ]

    @classmethod
    def from_dict(cls, values: dict[str, Any], *, ignore_unknown: bool = False) -> Self:
        """Validated parameters from ``{name: value}``; missing names keep their defaults.

        Raises:
            ConfigError: unknown name (unless ``ignore_unknown``), wrong type or out of range.
        """
        fields = {f.name: f for f in dataclasses.fields(cls)}
        kwargs: dict[str, Any] = {}
        for name, value in values.items():
            if name not in fields:
                if ignore_unknown or name in _ROS_STANDARD_PARAMS or name.startswith("qos_"):
                    continue
                raise ConfigError(f"unknown parameter '{name}'")
            kwargs[name] = _coerce(fields[name], value)
        return cls(**kwargs)

    @classmethod
    def from_yaml(cls, path: str | Path, node_name: str = NODE_NAME) -> Self:
        """Load a ROS 2 parameter file (``node: ros__parameters: {...}``).

        The ``/**`` wildcard section applies first, then ``/**/node_name``,
        ``node_name`` and ``/node_name`` (later sections override earlier ones).

        Raises:
            ConfigError: unreadable file, bad structure, or an invalid value.
        """
        return cls.from_dict(yaml_values(path, node_name))

    @classmethod
    def from_yaml_files(cls, paths: list[str | Path], node_name: str = NODE_NAME) -> Self:
        """Parameter files applied in order, as ``--params-file A --params-file B`` does.

        Each file sets only the names it holds; a later file overrides an earlier one.

        Raises:
            ConfigError: an unreadable file, bad structure, or an invalid value
                (the file is named when its own values are invalid).
        """
        merged: dict[str, Any] = {}
        for path in paths:
            values = yaml_values(path, node_name)
            try:
                cls.from_dict(values)
            except ConfigError as exc:
                raise ConfigError(f"{path}: {exc}") from None
            merged.update(values)
        return cls.from_dict(merged)

    def to_dict(self) -> dict[str, Any]:
        """``{name: value}`` of every parameter; arrays as lists (as JSON and YAML hold them)."""
        return {
            k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()
        }

    def replace(self, **changes: Any) -> Self:
        """Validated copy with some parameters changed."""
        return type(self).from_dict({**self.to_dict(), **changes})


@dataclass(frozen=True)
class NodeConfig(_Parameters):
    """The node's own parameters: topics, QoS, /tf, lifecycle, the process (not the back end's)."""

    # ------------------------------------------------------------ topics, QoS
    odom_topic: str = _param("odom", "odometry input topic (nav_msgs/Odometry)", read_only=True)
    loop_closure_topic: str = _param(
        "loop_closures",
        "loop-closure input topic (posegraph_msgs/LoopClosure)",
        read_only=True,
    )
    loop_closure_odom_topic: str = _param(
        "loop_closures_odom",
        "loop-closure input topic in the nav_msgs/Odometry convention of doc/node.md",
        read_only=True,
    )
    pose_prior_topic: str = _param(
        "pose_priors",
        "absolute pose input topic (geometry_msgs/PoseWithCovarianceStamped, map frame)",
        read_only=True,
    )
    odom_qos_depth: int = _param(
        1000,
        "history depth of the odometry subscription (a burst beyond it is lost)",
        min=1,
        max=100000,
        read_only=True,
    )
    loop_closure_qos_depth: int = _param(
        1000,
        "history depth of the loop-closure and pose-prior subscriptions",
        min=1,
        max=100000,
        read_only=True,
    )
    odom_qos_reliability: str = _param(
        "reliable",
        "reliability of the odometry subscription",
        choices=("reliable", "best_effort"),
        read_only=True,
    )
    publish_tf: bool = _param(True, "publish map->odom on /tf when tf2_msgs is available")
    transform_publish_period: float = _param(
        0.05,
        "period of the map->odom timer on /tf, on the node clock (s); 0 = /tf only after "
        "updates, stamped with the newest odometry",
        min=0.0,
        max=10.0,
        read_only=True,
    )
    transform_timeout: float = _param(
        0.1,
        "the map->odom timer stamps each transform this far after now (future-dated, so "
        "lookups at fresh sensor stamps do not extrapolate) (s)",
        min=0.0,
        max=10.0,
    )

    # ---------------------------------------------------------------- lifecycle
    autostart: bool = _param(
        True,
        "configure and activate at start-up; false = stay unconfigured until ~/change_state "
        "(a launch file or lifecycle manager drives the transitions)",
        read_only=True,
    )

    # ------------------------------------------------ GNSS fixes (converted before the back end)
    gps_topic: str = _param(
        "",
        "sensor_msgs/NavSatFix input topic, fixes become x/y priors in a local ENU map_frame "
        "(x east, y north); '' = off",
        read_only=True,
    )
    gps_datum: tuple[float, ...] = _param(
        (),
        "map origin [latitude_deg, longitude_deg, altitude_m] (WGS-84); [] = the first "
        "accepted fix",
        min=-_BIG,
        max=_BIG,
        read_only=True,
        item_type=float,
        lengths=(0, 3),
    )
    gps_lever_arm_xy: tuple[float, ...] = _param(
        (0.0, 0.0),
        "GNSS antenna position [x, y] in base_frame (m); the prior is on the base",
        min=-1000.0,
        max=1000.0,
        read_only=True,
        item_type=float,
        lengths=(2,),
    )
    gps_default_sigma_m: float = _param(
        5.0,
        "x/y sigma of a fix with position_covariance_type UNKNOWN or an unusable covariance (m)",
        min=1e-6,
        max=_BIG,
        read_only=True,
    )
    gps_max_sigma_m: float = _param(
        0.0,
        "drop a fix whose largest horizontal sigma exceeds this (m); 0 = keep every fix",
        min=0.0,
        max=_BIG,
        read_only=True,
    )

    # ------------------------------------------------------------------ process
    gil_switch_interval_sec: float = _param(
        0.0005,
        "the node sets Python's thread switch interval to this at start-up, so odometry "
        "callbacks get the interpreter back quickly while a solve runs (s); 0 = leave Python's",
        min=0.0,
        max=0.1,
        read_only=True,
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.gps_datum and (abs(self.gps_datum[0]) > 90.0 or abs(self.gps_datum[1]) > 180.0):
            raise ConfigError(
                f"parameter 'gps_datum' = {list(self.gps_datum)!r} is out of range: latitude "
                "must be in [-90, 90] and longitude in [-180, 180] degrees"
            )
        # One topic cannot carry two message types: rcl refuses the second subscription.
        typed, odom = (
            t.strip().lstrip("/") for t in (self.loop_closure_topic, self.loop_closure_odom_topic)
        )
        if typed == odom:
            raise ConfigError(
                f"parameters 'loop_closure_topic' and 'loop_closure_odom_topic' both name "
                f"{self.loop_closure_topic!r}: one topic has one message type. For a front end "
                "that publishes nav_msgs/Odometry closures on it, move the typed input away, "
                f"e.g. loop_closure_topic:=loop_closures_typed loop_closure_odom_topic:={odom}"
            )


@dataclass(frozen=True)
class BackendConfig(_Parameters):
    """The back end's parameters: frames, input checks, keyframes, covariances, solving, saving."""

    # ------------------------------------------------------------ frames
    map_frame: str = _param("map", "global frame of the Path and priors", read_only=True)
    odom_frame: str = _param("odom", "odometry frame (child of map_frame)", read_only=True)
    base_frame: str = _param(
        "base_link",
        "robot body frame, the odometry's child_frame_id; '' = the first odometry message's",
        read_only=True,
    )
    prior_frames: tuple[str, ...] = _param(
        (),
        "static frames pose priors may be stated in besides map_frame: entries "
        "'FRAME X Y YAW', the pose of FRAME in map_frame (m, m, rad)",
        read_only=True,
        item_type=str,
    )

    # ------------------------------------------------------------ input checks
    max_tilt_rad: float = _param(
        0.3,
        "drop a pose whose roll or pitch exceeds this (rad): the robot is not planar",
        min=0.0,
        max=math.pi,
    )
    quaternion_norm_tolerance: float = _param(
        0.01,
        "a quaternion with | |q| - 1 | up to this is normalized, beyond it dropped",
        min=0.0,
        max=1.0,
    )

    # ------------------------------------------------------------------- keyframes
    min_translation_m: float = _param(
        0.2, "new keyframe when translation since the last one reaches this (m)", min=0.0, max=_BIG
    )
    min_rotation_rad: float = _param(
        0.2, "new keyframe when rotation since the last one reaches this (rad)", min=0.0, max=_BIG
    )
    max_interval_sec: float = _param(
        0.0,
        "new keyframe when this much time passed since the last one (s); 0 = off",
        min=0.0,
        max=_BIG,
    )

    # ------------------------------------------------------- odometry covariance
    covariance_mode: str = _param(
        "motion_scaled",
        "odometry factor covariance: fixed sigmas, motion-scaled sigmas, or the message's",
        choices=("fixed", "motion_scaled", "message"),
    )
    fixed_sigma_x_m: float = _param(
        0.05, "fixed mode: forward sigma per keyframe step (m)", min=1e-9, max=_BIG
    )
    fixed_sigma_y_m: float = _param(
        0.05, "fixed mode: lateral sigma per keyframe step (m)", min=1e-9, max=_BIG
    )
    fixed_sigma_yaw_rad: float = _param(
        0.02, "fixed mode: yaw sigma per keyframe step (rad)", min=1e-9, max=_BIG
    )
    motion_sigma_xy_floor_m: float = _param(
        0.005, "motion_scaled: translation sigma of a step without motion (m)", min=1e-9, max=_BIG
    )
    motion_sigma_yaw_floor_rad: float = _param(
        0.002, "motion_scaled: yaw sigma of a step without motion (rad)", min=1e-9, max=_BIG
    )
    motion_sigma_xy_per_m: float = _param(
        0.05, "motion_scaled: translation sigma per metre travelled (m/m)", min=0.0, max=_BIG
    )
    motion_sigma_xy_per_rad: float = _param(
        0.01, "motion_scaled: translation sigma per radian turned (m/rad)", min=0.0, max=_BIG
    )
    motion_sigma_yaw_per_m: float = _param(
        0.01, "motion_scaled: yaw sigma per metre travelled (rad/m)", min=0.0, max=_BIG
    )
    motion_sigma_yaw_per_rad: float = _param(
        0.05, "motion_scaled: yaw sigma per radian turned (rad/rad)", min=0.0, max=_BIG
    )
    min_covariance_eigenvalue: float = _param(
        1e-12,
        "floor applied to the eigenvalues of message covariances (units^2)",
        min=1e-300,
        max=_BIG,
    )

    # ------------------------------------------------- loop closures and priors
    loop_sigma_x_m: float = _param(
        0.1, "loop closure x sigma when the message has none (m, frame i)", min=1e-9, max=_BIG
    )
    loop_sigma_y_m: float = _param(
        0.1, "loop closure y sigma when the message has none (m, frame i)", min=1e-9, max=_BIG
    )
    loop_sigma_yaw_rad: float = _param(
        0.05, "loop closure yaw sigma when the message has none (rad)", min=1e-9, max=_BIG
    )
    prior_sigma_xy_m: float = _param(
        0.5, "pose prior x/y sigma when the message has none (m, map frame)", min=1e-9, max=_BIG
    )
    prior_sigma_yaw_rad: float = _param(
        0.1, "pose prior yaw sigma when the message has none (rad)", min=1e-9, max=_BIG
    )
    first_pose_prior_sigma_xy_m: float = _param(
        0.001,
        "sigma of the prior fixing the first keyframe at its odometry pose (m)",
        min=1e-9,
        max=_BIG,
    )
    first_pose_prior_sigma_yaw_rad: float = _param(
        0.001, "yaw sigma of the prior on the first keyframe (rad)", min=1e-9, max=_BIG
    )
    stamp_tolerance_sec: float = _param(
        0.01, "a stamp this close to a keyframe uses that keyframe (s)", min=0.0, max=_BIG
    )
    odom_buffer_size: int = _param(
        20000,
        "odometry messages kept for interpolation (count)",
        min=2,
        max=10_000_000,
        read_only=True,
    )
    odom_buffer_sec: float = _param(
        300.0, "odometry kept for interpolation (s of stamps); 0 = count only", min=0.0, max=_BIG
    )
    loop_queue_size: int = _param(
        100,
        "closures and priors waiting for odometry (count)",
        min=1,
        max=1_000_000,
        read_only=True,
    )
    loop_queue_timeout_sec: float = _param(
        5.0, "a waiting closure is dropped after this much stamp time (s)", min=0.0, max=_BIG
    )
    rejected_history_size: int = _param(
        1000,
        "rejected closures kept for markers and diagnostics (count)",
        min=0,
        max=1_000_000,
        read_only=True,
    )
    loop_chi2_gate: float = _param(
        0.0,
        "reject a new closure whose Mahalanobis chi2 against the current estimate, with the "
        "joint pose uncertainty, exceeds this (3 dof: 16.27 keeps 99.9% of true ones); 0 = off",
        min=0.0,
        max=_BIG,
    )
    optimize_on_loop_closure: bool = _param(
        True, "solve right away when a loop closure is accepted"
    )

    # -------------------------------------------------------------------- solver
    optimize_period_sec: float = _param(
        1.0, "period of the optimize timer (s)", min=0.001, max=_BIG
    )
    max_iterations: int = _param(50, "solver iteration cap per solve", min=1, max=100000)
    max_solve_time_sec: float = _param(
        0.0,
        "wall-time budget of one solve, checked between iterations; the next solve goes on "
        "from where it stopped (s); 0 = none (a budget that triggers makes replays "
        "timing-dependent)",
        min=0.0,
        max=_BIG,
    )
    solver_rel_chi2_tol: float = _param(
        1e-10,
        "solver stops when a step lowers chi2 by less than this fraction "
        "(tight: the online estimate equals the batch optimum)",
        min=0.0,
        max=1.0,
    )
    solver_step_tol: float = _param(
        1e-9, "solver stops when the step norm is below this", min=0.0, max=_BIG
    )
    solver_mode: str = _param(
        "incremental",
        "timer and loop-closure solves: incremental (a Bayes tree: only the cliques of what "
        "changed are re-eliminated, only what went nonlinear is relinearized; each estimate "
        "within 0.1% chi2 of the optimum) or batch (the whole graph every time); ~/optimize "
        "and a replay's final solve are batch either way",
        choices=("incremental", "batch"),
    )
    compute_pose_covariance: bool = _param(
        True,
        "after each solve, ~/pose covariance from the marginal of the newest keyframe "
        "(three triangular solves with the solve's factorization); "
        "false: odometry-propagated covariance only",
    )
    robust_kernel: str = _param(
        "none",
        "robust kernel on loop closures",
        choices=("none", "huber", "cauchy", "dcs"),
    )
    robust_scale: float = _param(
        1.0, "robust kernel width in sqrt(chi2) units (DCS: Phi)", min=1e-9, max=_BIG
    )

    # ---------------------------------------------------------------------- time
    clock_jump_threshold_sec: float = _param(
        1.0,
        "a backwards clock or odometry-stamp jump larger than this is a jump (s)",
        min=0.0,
        max=_BIG,
    )
    clock_jump_action: str = _param(
        "reset", "what a backwards clock jump does", choices=("reset", "ignore")
    )
    max_odom_gap_sec: float = _param(
        2.0,
        "odometry silent longer than this (s) is a gap: the motion across it gets a weak "
        "factor (odom_gap_sigma_*); 0 = off",
        min=0.0,
        max=_BIG,
    )
    odom_gap_sigma_xy_m: float = _param(
        10.0, "x/y sigma added to the odometry factor across a gap (m)", min=1e-9, max=_BIG
    )
    odom_gap_sigma_yaw_rad: float = _param(
        1.0, "yaw sigma added to the odometry factor across a gap (rad)", min=1e-9, max=_BIG
    )

    # --------------------------------------------------------------- persistence
    save_path: str = _param("", "~/save_graph and autosave write <save_path> (.g2o) + .json")
    load_path: str = _param(
        "", "resume from this saved graph at start-up; empty = start fresh", read_only=True
    )
    autosave_period_sec: float = _param(
        0.0, "autosave to save_path every this many seconds; 0 = off", min=0.0, max=_BIG
    )
    localization_window_keyframes: int = _param(
        50,
        "in localization mode, live keyframes kept beyond the fixed map; older ones are "
        "dropped into a prior on the window start (count)",
        min=1,
        max=10_000_000,
    )
    log_throttle_sec: float = _param(
        5.0, "at most one warning per reason per this many seconds", min=0.0, max=_BIG
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_frames(self.map_frame, self.odom_frame, self.base_frame)
        try:
            parse_prior_frames(self.prior_frames, self.map_frame)
        except ValueError as exc:
            raise ConfigError(f"parameter 'prior_frames': {exc}") from None


@dataclass(frozen=True)
class Config(BackendConfig, NodeConfig):
    """All parameters (flat ROS names): the node's part and the back end's part.

    Build with from_dict / from_yaml to validate. :meth:`backend_part` is what
    the back end takes (``Backend`` also accepts a whole Config).
    """

    def backend_part(self) -> BackendConfig:
        """The back end's parameters of this configuration."""
        return BackendConfig(**_values(self, BackendConfig))

    def node_part(self) -> NodeConfig:
        """The node's own parameters of this configuration."""
        return NodeConfig(**_values(self, NodeConfig))


def _values(config: Any, part: type) -> dict[str, Any]:
    """``{name: value}`` of ``config`` for the fields of the dataclass ``part``."""
    return {f.name: getattr(config, f.name) for f in dataclasses.fields(part)}


def yaml_values(path: str | Path, node_name: str = NODE_NAME) -> dict[str, Any]:
    """``{name: value}`` a ROS 2 parameter file sets for the node (see ``from_yaml``).

    Raises:
        ConfigError: unreadable file or bad structure.
    """
    try:
        text = Path(path).read_text(encoding="utf-8")
        doc = yaml.safe_load(text) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ConfigError(f"cannot read parameter file {path}: {exc}") from exc
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: top level must be a mapping of node names")
    merged: dict[str, Any] = {}
    bare = node_name.lstrip("/")
    for key in ("/**", f"/**/{bare}", bare, f"/{bare}"):
        section = doc.get(key)
        if section is None:
            continue
        if not isinstance(section, dict) or not isinstance(
            section.get("ros__parameters", {}), dict
        ):
            raise ConfigError(f"{path}: section '{key}' needs a ros__parameters mapping")
        merged.update(_flatten(section.get("ros__parameters") or {}))
    return merged


def _flatten(params: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested ROS parameter mapping to dotted flat names."""
    out: dict[str, Any] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def _check_frames(map_frame: str, odom_frame: str, base_frame: str) -> None:
    """REP-105's chain map -> odom -> base: named, and three different frames.

    Raises:
        ConfigError: an empty map or odom frame, or two of the frames equal
            (the map->odom transform would be published between one frame).
    """
    names = {"map_frame": map_frame, "odom_frame": odom_frame, "base_frame": base_frame}
    for name in ("map_frame", "odom_frame"):
        if not names[name].strip():
            raise ConfigError(f"parameter '{name}' must name a frame, got {names[name]!r}")
    bare = {n: v.strip().lstrip("/") for n, v in names.items() if v.strip()}
    for a, b in (
        ("map_frame", "odom_frame"),
        ("map_frame", "base_frame"),
        ("odom_frame", "base_frame"),
    ):
        if a in bare and b in bare and bare[a] == bare[b]:
            raise ConfigError(
                f"parameters '{a}' {names[a]!r} and '{b}' {names[b]!r} name one frame: "
                "map -> odom -> base must be three different frames (REP-105)"
            )


def _range_text(f: dataclasses.Field) -> str:
    meta = f.metadata
    if meta["item_type"] is not None:
        lengths = " or ".join(str(n) for n in meta["lengths"] or ()) or "any number of"
        bounds = f" in [{meta['min']}, {meta['max']}]" if meta["min"] is not None else ""
        return f"a list of {lengths} {meta['item_type'].__name__}s{bounds}"
    if meta["choices"]:
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    if meta["min"] is not None or meta["max"] is not None:
        return f"a {type(f.default).__name__} in [{meta['min']}, {meta['max']}]"
    return f"a {type(f.default).__name__}"


def _coerce(f: dataclasses.Field, value: Any) -> Any:
    """Value converted to the field's type (int -> float allowed), else ConfigError."""
    kind = type(f.default)
    if kind is tuple:
        return _coerce_array(f, value)
    if kind is bool:
        if isinstance(value, bool):
            return value
    elif kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
    elif kind is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif kind is str and isinstance(value, str):
        return value
    raise ConfigError(f"parameter '{f.name}' = {value!r} is invalid: expected {_range_text(f)}")


def _coerce_array(f: dataclasses.Field, value: Any) -> tuple:
    """An array parameter's value (list, tuple or rclpy's array.array) as a tuple."""
    item = f.metadata["item_type"]
    if not isinstance(value, (str, bytes, dict)) and hasattr(value, "__iter__"):
        items = list(value)
        if item is float and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in items
        ):
            return tuple(float(v) for v in items)
        if item is str and all(isinstance(v, str) for v in items):
            return tuple(items)
    raise ConfigError(f"parameter '{f.name}' = {value!r} is invalid: expected {_range_text(f)}")


def _check_value(f: dataclasses.Field, value: Any) -> None:
    """Raise ConfigError when ``value`` breaks the field's type, range or choices."""
    _coerce(f, value)
    meta = f.metadata
    if isinstance(value, tuple):
        lengths = meta["lengths"]
        numbers = [v for v in value if isinstance(v, float)]
        if (
            (lengths is not None and len(value) not in lengths)
            or not all(math.isfinite(v) for v in numbers)
            or (meta["min"] is not None and any(v < meta["min"] for v in numbers))
            or (meta["max"] is not None and any(v > meta["max"] for v in numbers))
        ):
            raise ConfigError(
                f"parameter '{f.name}' = {list(value)!r} is out of range: expected {_range_text(f)}"
            )
        return
    bad = False
    if isinstance(value, float) and not math.isfinite(value):
        bad = True
    if meta["min"] is not None and value < meta["min"]:
        bad = True
    if meta["max"] is not None and value > meta["max"]:
        bad = True
    if meta["choices"] is not None and value not in meta["choices"]:
        bad = True
    if bad:
        raise ConfigError(
            f"parameter '{f.name}' = {value!r} is out of range: expected {_range_text(f)}"
        )
