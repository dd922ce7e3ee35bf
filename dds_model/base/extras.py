"""The optional dependency groups (pyproject's extras) and the one error a command gives when its group is missing.

The core (``dds simulate``, ``train``, ``export``, ``diagnose``, ``optimize``, ``noise-study``, ``stereo-eval``,
``bench``) needs only the base install. The rest needs an extra: ``node`` (``dds node``, ``dds recover``,
``dds bench-node``; the ``dds_node`` package), ``ros`` (the node's ROS 2 DDS output), ``dataset``
(``dds render-dataset``, ``dds bench-dataset``). The packages that need one call ``require`` before importing it, so
a missing group is one line naming the extra to install (``MissingExtra``, a ``DDSError``: the CLI prints it and exits
2), not an ImportError from deep inside a sink.
"""

from __future__ import annotations

import importlib.util

from dds_model.base.errors import DDSError

# extra -> the top-level modules it installs (the import names, not the distribution names).
EXTRAS: dict[str, tuple[str, ...]] = {
    "node": ("zenoh", "mcap", "foxglove", "rosbags", "mcap_ros2", "pyrealsense2"),
    "ros": ("cyclonedds", "rosbags"),
    "dataset": ("ray",),
}


class MissingExtra(DDSError, ImportError):
    """An optional dependency group is not installed (an ImportError too, for code that expects one)."""

    def __init__(self, extra: str, module: str, what: str):
        super().__init__(f"{what} needs the optional dependencies [{extra}] (no module {module!r}): "
                         f"pip install 'dds[{extra}]'")  # fmt: skip
        self.extra = extra
        self.name = module


def missing(extra: str) -> str | None:
    """The first module of ``extra`` that cannot be imported here, or None when the group is installed. Looks the
    modules up without importing them (``importlib.util.find_spec``)."""
    for module in EXTRAS[extra]:
        try:
            if importlib.util.find_spec(module) is None:
                return module
        except (ImportError, ValueError):  # a blocked or half-installed module
            return module
    return None


def require(extra: str, what: str) -> None:
    """Raise ``MissingExtra`` unless every module of ``extra`` can be imported; ``what`` names the part that needs
    it in the message (``"dds node"``, ``"dds_node"``).

    Raises:
        MissingExtra: the first missing module, with the extra to install.
    """
    module = missing(extra)
    if module is not None:
        raise MissingExtra(extra, module, what)


def extra_of(module: str | None) -> str | None:
    """The extra whose group installs the top-level module of the dotted name ``module``, or None."""
    top = (module or "").split(".")[0]
    return next((extra for extra, modules in EXTRAS.items() if top in modules), None)
