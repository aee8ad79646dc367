"""Data: captures to rays. The dataparsers (and the bundled scene), the input checks, the datamanager and the scene description derived from the poses."""

from typing import Any

_DATAPARSERS = ("PoroAutoDataParserConfig", "PoroBlenderDataParserConfig", "PoroBlender", "BUNDLED_SCENE")


def __getattr__(name: str) -> Any:
    """The dataparsers' names, where a run saved before the stage subpackages finds them (``poro_nerfstudio.data``
    was their module then); imported on first use (:mod:`poro_nerfstudio.data.dataparsers` imports nerfstudio)."""
    if name in _DATAPARSERS:
        from poro_nerfstudio.data import dataparsers

        return getattr(dataparsers, name)
    raise AttributeError(f"module 'poro_nerfstudio.data' has no attribute {name!r}")
