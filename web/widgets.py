"""Which controls a tab may use, from the loop's state and whether the tab holds control."""

from __future__ import annotations

from dataclasses import dataclass

METHOD_LABELS: dict[str, str] = {
    "diff": "DIFF",
    "rdiff": "R-DIFF",
    "tadiff": "TA-DIFF",
    "cdiff": "C-DIFF (certified)",
    "auto": "auto",
}
"""Dropdown label of each method the operator may pick, in display order."""


@dataclass(frozen=True)
class WidgetStates:
    """True means enabled. `estop` is always True: every tab can stop the cell."""

    take_control: bool
    release_control: bool
    engage: bool
    disengage: bool
    reset: bool
    estop: bool
    gripper: bool
    target: bool
    method: bool


def widget_states(
    *, holds_control: bool, engaged: bool, estop: bool, fault: str | None, fitting: bool = False
) -> WidgetStates:
    """Enabled flags for one tab.

    Engaging needs a clear loop (no e-stop, no fault); reset only makes sense when
    disengaged; the target cannot move while stopped; one refit at a time.
    """
    owner = holds_control
    clear = not estop and fault is None
    return WidgetStates(
        take_control=not owner,
        release_control=owner,
        engage=owner and not engaged and clear,
        disengage=owner and engaged,
        reset=owner and not engaged,
        estop=True,
        gripper=owner and not estop,
        target=owner and not estop,
        method=owner and not fitting,
    )


def method_choices(available: tuple[str, ...] | list[str]) -> tuple[tuple[str, str], ...]:
    """(method, label) pairs the dropdown offers: the paper's three and, when `available`
    has them, the certified and automatic methods; unknown names (baselines) are left out."""
    names = set(available)
    return tuple((m, label) for m, label in METHOD_LABELS.items() if m in names)


def method_from_label(label: str, choices: tuple[tuple[str, str], ...]) -> str:
    for method, shown in choices:
        if shown == label:
            return method
    raise KeyError(f"method: no method is labelled {label!r}")


def label_of(method: str) -> str:
    return METHOD_LABELS.get(method, method)
