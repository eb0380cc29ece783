"""Where emobot keeps files outside a run's output: the cache and the model directory.

One rule for every caller (``emobot models fetch``, ``emobot doctor``, replay's model lookup,
the face interpreter): ``$EMOBOT_MODEL_DIR`` if set, else ``models`` in the user cache directory
that :mod:`platformdirs` gives for ``emobot`` (on Linux ``$XDG_CACHE_HOME/emobot``, else
``~/.cache/emobot``; the platform's own place on macOS and Windows). Light on purpose: importing
this pulls in no model converter.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import platformdirs

APP_NAME = "emobot"
#: the converted mini-Xception (``emobot models fetch``) in :func:`model_dir`
FACE_MODEL_FILENAME = "mini_xception_fer.onnx"


def cache_dir() -> Path:
    """The user cache directory for emobot (platformdirs; follows ``$XDG_CACHE_HOME`` on Linux)."""
    return Path(platformdirs.user_cache_dir(APP_NAME, appauthor=False))


def model_dir(environ: Mapping[str, str] | None = None) -> Path:
    """``$EMOBOT_MODEL_DIR`` (looked up in ``environ``, default the process environment), else
    ``<cache_dir>/models``."""
    env = os.environ if environ is None else environ
    explicit = env.get("EMOBOT_MODEL_DIR")
    if explicit:
        return Path(explicit).expanduser()
    return cache_dir() / "models"


def face_model_path(environ: Mapping[str, str] | None = None) -> Path:
    """The fetched face model in :func:`model_dir`."""
    return model_dir(environ) / FACE_MODEL_FILENAME
