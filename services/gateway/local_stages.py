"""Perception and registration inside the gateway (``BREATHVL_STAGES=local``): a
stack without perception and registration services, where no frame or depth map
crosses a process. Measured on 2 cores it is a little faster for one live session
and slower for two or three than the remote services (one process's interpreter
lock serializes every session's stages; docs/configuration.md), so ``remote`` stays
the default.
The stages are the library's (:func:`breathvl.tracking.tracker.local_stages`, what
``breathvl track`` runs), built with the perception and registration services' own
settings (``BREATHVL_DEPTH_BACKEND``, ``BREATHVL_DEPTH_MODEL``,
``BREATHVL_LANDMARK_MODEL``, ``BREATHVL_ONNX_PROVIDERS``, ``BREATHVL_RENDER_THREADS``),
so a session's poses are those of the remote services (``BREATHVL_STAGES=remote``,
the default and the scale-out path).
"""

from __future__ import annotations

import threading

from breathvl.airway.map import AirwayMap
from breathvl.perception.base import DepthEstimator, LandmarkDetector
from breathvl.perception.depth import make_depth_estimator
from breathvl.perception.providers import parse_providers
from breathvl.perception.shipped import resolve_landmark_model
from breathvl.perception.stage import Perception
from breathvl.registration.stage import Registrar
from breathvl.tracking.methods import Method
from breathvl.tracking.tracker import TrackerSettings, local_stages
from services.gateway.camera import SessionCamera
from services.gateway.settings import GatewaySettings


class LocalStages:
    """The gateway's in-process stages (see the module docstring). The landmark
    model, when one is configured, is loaded once and shared by the sessions."""

    def __init__(self, settings: GatewaySettings) -> None:
        self.settings = settings
        self.providers = parse_providers(settings.onnx_providers, blank_is_default=True)
        self._landmarks: LandmarkDetector | None = None
        self._lock = threading.Lock()
        self._loaded = False

    def landmarks(self) -> LandmarkDetector | None:
        with self._lock:
            if not self._loaded:
                model = resolve_landmark_model(self.settings.landmark_model)
                if model is not None:
                    from breathvl.perception.landmarks import OnnxLandmarkDetector

                    self._landmarks = OnnxLandmarkDetector(model, providers=self.providers)
                self._loaded = True
            return self._landmarks

    def depth_estimator(self, camera: SessionCamera) -> DepthEstimator:
        """The depth estimator of the session's working camera (with a real scope's
        calibrated vignetting, as the perception service builds it)."""
        s = self.settings
        optics = camera.optics
        k = camera.intrinsics
        return make_depth_estimator(
            s.depth_backend, camera.working.working, s.depth_model, self.providers,
            vignetting=optics.vignetting if optics is not None else None,
            vignetting_size=(k.width, k.height))

    def build(self, amap: AirwayMap, camera: SessionCamera, method: Method,
              tracker: TrackerSettings) -> tuple[Perception, Registrar | None]:
        """The session's perception (at the working resolution, inside a real scope's
        field of view) and registrar (None for a method that does not register).
        Raises ValueError for a field of view that leaves too few grid cells."""
        return local_stages(amap, camera.intrinsics, method, self.depth_estimator(camera),
                            self.landmarks(), tracker,
                            render_threads=self.settings.render_threads,
                            working_resolution=True, optics=camera.optics)
