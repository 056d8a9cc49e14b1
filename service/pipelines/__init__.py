"""The service's concurrent jobs, one small class each, wired by :class:`Orchestrator`.

Read a sensor's path down one module: a LiDAR scan through ``geometry``, a
camera frame through ``camera`` then ``friction``, the VLM's part in ``vlm``,
the cost in ``fusion`` and every output grid in ``publish``.
"""

from service.pipelines.context import Runtime, map_params_from_config
from service.pipelines.orchestrator import Orchestrator, OrchestratorError

__all__ = ["Orchestrator", "OrchestratorError", "Runtime", "map_params_from_config"]
