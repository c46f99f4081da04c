"""The ROS-free back end's policy: class Backend, its inputs, checks, schedule and outputs.

``from posegraph_ros.backend import Backend, Config, BackendConfig`` keeps working.
"""

from posegraph_ros.backend.backend import Backend
from posegraph_ros.backend.config import BackendConfig, Config

__all__ = ["Backend", "BackendConfig", "Config"]
