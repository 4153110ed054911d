"""The perception models shipped with the library (trained by ``make models``).

They live in ``breathvl/perception/models/`` as ``<task>.onnx`` with their card
``<task>.json`` (``docs/model-card.md``); a hospital's own exported models are
given by path instead and replace them.
"""

from __future__ import annotations

from pathlib import Path

SHIPPED_DIR = Path(__file__).resolve().parent / "models"
TASKS = ("depth", "landmarks")


def shipped_model_path(task: str) -> Path:
    """Where the shipped model of ``task`` (``depth`` or ``landmarks``) lives, whether
    or not it is there."""
    if task not in TASKS:
        raise ValueError(f"unknown perception task {task!r}; known: {', '.join(TASKS)}")
    return SHIPPED_DIR / f"{task}.onnx"


def shipped_model(task: str) -> Path | None:
    """The shipped model file of ``task``, or None when this installation has none."""
    p = shipped_model_path(task)
    return p if p.is_file() and p.with_suffix(".json").is_file() else None


SHIPPED = "shipped"
"""The value of a model setting (``--depth-model``, ``--landmark-model``,
``BREATHVL_DEPTH_MODEL``, ``BREATHVL_LANDMARK_MODEL``) that means the shipped model."""


def configured_model(model: str | Path | None, task: str) -> Path | None:
    """The model file a setting names: None for none, the shipped one for ``shipped``."""
    from breathvl.errors import BreathVLError

    if model in (None, ""):
        return None
    if str(model) == SHIPPED:
        path = shipped_model(task)
        if path is None:
            raise BreathVLError(f"no {task} model is shipped in {SHIPPED_DIR} (run make "
                                "models), so 'shipped' names nothing")
        return path
    return Path(model)


def resolve_depth(backend: str, model: str | Path | None) -> tuple[str, Path | None]:
    """The depth backend and model file to use.

    ``auto`` (the default everywhere): ``onnx`` when a model file is configured
    (a path, or ``shipped``), else the classical ``shading``. The default is not the
    shipped model because the tracking benchmark does not favour it (docs/perception-models.md). ``onnx`` without a model uses the shipped one; ``shading``
    takes no model.

    Raises BreathVLError for an unknown backend, ``onnx`` with no model at all,
    ``shipped`` when nothing is shipped, or ``shading`` with a model file.
    """
    from breathvl.errors import BreathVLError

    if backend not in ("auto", "shading", "onnx"):
        raise BreathVLError(f"unknown depth backend {backend!r}; known: auto, shading, onnx")
    given = configured_model(model, "depth")
    if backend == "shading":
        if given is not None:
            raise BreathVLError("the shading depth backend takes no model file "
                                f"(got {given}); use --depth-backend onnx or auto")
        return "shading", None
    if given is not None:
        return "onnx", given
    if backend == "auto":
        return "shading", None
    path = shipped_model("depth")
    if path is None:
        raise BreathVLError("the onnx depth backend needs a model file (--depth-model / "
                            f"BREATHVL_DEPTH_MODEL) and none is shipped in {SHIPPED_DIR}")
    return "onnx", path


def resolve_landmark_model(model: str | Path | None) -> Path | None:
    """The landmark model file to use: None or empty = none (lumens only, the default:
    on the held-out cases the lumen detector is the better landmark source),
    ``shipped`` = the shipped model (BreathVLError when there is none), else the path."""
    return configured_model(model, "landmarks")
