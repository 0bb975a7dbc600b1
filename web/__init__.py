"""The Viser operator UI."""

from web.config import UIConfig
from web.control import ControlArbiter, ControlState
from web.errors import UIConfigError, UIError
from web.lattice import Lattice, grid_segments, warped_lattice
from web.meshes import CellMeshes, MeshAsset, cell_meshes, decimate
from web.ports import ActiveMap, MapLike, MapPort, TeleopPort
from web.posing import CellPoser
from web.ui import OperatorUI, UIStats
from web.widgets import WidgetStates, method_choices, widget_states

__all__ = [
    "ActiveMap",
    "CellMeshes",
    "CellPoser",
    "ControlArbiter",
    "ControlState",
    "Lattice",
    "MapLike",
    "MapPort",
    "MeshAsset",
    "OperatorUI",
    "TeleopPort",
    "UIConfig",
    "UIConfigError",
    "UIError",
    "UIStats",
    "WidgetStates",
    "cell_meshes",
    "decimate",
    "grid_segments",
    "method_choices",
    "warped_lattice",
    "widget_states",
]
