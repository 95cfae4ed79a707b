"""The run's camera models, kept under this name for the image backends that import it here; the models, their
projections and their pixel Jacobians are defined once, in operators/fit/camera.py."""
from .fit.camera import (  # noqa: F401
    CAMERA_MODELS,
    MIN_DEPTH_M,
    PHONE_FOV_DEG,
    CameraModel,
    fit_translation,
    fit_weak_perspective,
    focal_from_fov,
    project,
    table_camera,
)
