"""The node's typed services for maps: save to a file, load one, add a closure, switch mode.

``~/save_graph_as`` (``posegraph_msgs/SaveGraph``), ``~/load_graph``
(``LoadGraph``), ``~/add_loop_closure`` (``AddLoopClosure``) and ``~/set_mode``
(``SetMode``) translate requests to the back end's plain-value calls
(:meth:`Backend.save`, :meth:`Backend.load`, :meth:`Backend.add_loop_closure`,
:meth:`Backend.set_mode`) and its answers to responses. A refused request
answers ``success=False`` with the reason and leaves the graph as it was.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

import msg_adapters as ma
from posegraph_msgs.srv import AddLoopClosure, LoadGraph, SaveGraph, SetMode
from posegraph_ros.backend.backend import Backend, PersistenceError
from posegraph_ros.backend.maps import LOAD_APPEND, LOAD_REPLACE, LOCALIZATION, MAPPING
from posegraph_ros.driver import ingest
from posegraph_ros.driver.session import Session

# Service name -> (type, handler method name).
SERVICES = {
    "save_graph_as": (SaveGraph, "save"),
    "load_graph": (LoadGraph, "load"),
    "add_loop_closure": (AddLoopClosure, "add_loop_closure"),
    "set_mode": (SetMode, "set_mode"),
}
_LOAD_MODES = {
    LoadGraph.Request.MODE_REPLACE: LOAD_REPLACE,
    LoadGraph.Request.MODE_APPEND: LOAD_APPEND,
}
_MODES = {SetMode.Request.MODE_MAPPING: MAPPING, SetMode.Request.MODE_LOCALIZATION: LOCALIZATION}
_MODE_CODES = {name: code for code, name in _MODES.items()}


class MapServices:
    """Handlers of the typed map services of one node."""

    def __init__(
        self,
        backend: Backend,
        session: Session,
        save_path: Callable[[], str],
        now_ns: Callable[[], int],
        logger: Any,
    ) -> None:
        """Args: the node's back end and session, its ``save_path`` and clock, its logger."""
        self._backend = backend
        self._session = session
        self._save_path = save_path
        self._now_ns = now_ns
        self._log = logger

    def save(self, request: SaveGraph.Request, response: SaveGraph.Response) -> Any:
        """Write ``filename`` (or ``save_path`` when empty) and its ``.json`` sidecar."""
        name = request.filename or self._save_path()
        if not name:
            response.success, response.message = False, "no filename given and save_path is empty"
            return response
        path = Path(name).expanduser().absolute()
        try:
            self._backend.save(path)
        except (OSError, ValueError) as exc:
            response.success, response.message = False, f"saving to {path} failed: {exc}"
            self._log.error(response.message)
            return response
        response.success, response.filename = True, str(path)
        response.message = f"saved {self._backend.num_poses} poses to {path}"
        return response

    def load(self, request: LoadGraph.Request, response: LoadGraph.Response) -> Any:
        """Load ``filename``, replacing or appending, with the optional initial pose."""
        response.num_poses = self._backend.num_poses
        mode = _LOAD_MODES.get(request.mode)
        if mode is None:
            response.success = False
            response.message = f"mode {request.mode} is not MODE_REPLACE (0) or MODE_APPEND (1)"
            return response
        if not request.filename:
            response.success, response.message = False, "filename is empty"
            return response
        pose = cov = None
        if request.has_initial_pose:
            try:
                pose = ma.pose_msg_to_xyt(request.initial_pose.pose)
            except ma.AdapterError as exc:
                response.success = False
                response.message = f"not loaded, graph unchanged: initial pose: {exc.reason}"
                return response
            cov = ma.planar_block(np.asarray(request.initial_pose.covariance, dtype=np.float64))
            if not np.any(cov):
                cov = None  # not stated: the prior_sigma_* defaults
        path = Path(request.filename).expanduser()
        try:
            num_poses = self._backend.load(path, mode=mode, initial_pose=pose, initial_cov=cov)
        except (PersistenceError, ValueError) as exc:
            response.success, response.message = False, f"not loaded, graph unchanged: {exc}"
            self._log.error(response.message)
            return response
        self._session.publish_all(self._now_ns())
        placed = " at the initial pose" if pose is not None else ""
        response.success, response.num_poses = True, num_poses
        response.message = f"{mode}: {path}{placed}; {num_poses} poses in the graph"
        self._log.info(response.message)
        return response

    def add_loop_closure(
        self, request: AddLoopClosure.Request, response: AddLoopClosure.Response
    ) -> Any:
        """Take a typed closure as if it came on the topic."""
        status = ingest.add_typed_loop_closure_msg(self._backend, request.loop_closure)
        self._session.after_input(self._now_ns(), odometry=False)
        response.success = bool(status.accepted or status.queued)
        response.message = status.reason
        return response

    def set_mode(self, request: SetMode.Request, response: SetMode.Response) -> Any:
        """Switch between mapping and localization."""
        mode = _MODES.get(request.mode)
        if mode is None:
            response.success = False
            response.message = (
                f"mode {request.mode} is not MODE_MAPPING (0) or MODE_LOCALIZATION (1)"
            )
        else:
            response.success, response.message = True, self._backend.set_mode(mode)
            self._log.info(response.message)
            self._session.publish_all(self._now_ns())
        response.mode = _MODE_CODES[self._backend.mode]
        return response
