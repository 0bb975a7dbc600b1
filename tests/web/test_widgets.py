import pytest

from web.widgets import label_of, method_choices, method_from_label, widget_states


def test_a_watching_tab_can_only_estop_and_take_control():
    w = widget_states(holds_control=False, engaged=True, estop=False, fault=None)
    assert w.estop and w.take_control
    assert not any([w.engage, w.disengage, w.reset, w.gripper, w.target, w.method])
    assert not w.release_control


def test_holder_engages_only_a_clear_disengaged_loop():
    assert widget_states(holds_control=True, engaged=False, estop=False, fault=None).engage
    assert not widget_states(holds_control=True, engaged=True, estop=False, fault=None).engage
    assert not widget_states(holds_control=True, engaged=False, estop=True, fault=None).engage
    assert not widget_states(
        holds_control=True, engaged=False, estop=False, fault="watchdog"
    ).engage


def test_estop_is_always_enabled():
    for owner in (True, False):
        for engaged in (True, False):
            for estop in (True, False):
                w = widget_states(holds_control=owner, engaged=engaged, estop=estop, fault="x")
                assert w.estop


def test_stopped_cell_takes_no_target_but_can_be_reset():
    w = widget_states(holds_control=True, engaged=False, estop=True, fault="e-stop")
    assert not w.target and not w.gripper and w.reset and not w.disengage


def test_disengage_only_when_engaged_and_reset_only_when_not():
    w = widget_states(holds_control=True, engaged=True, estop=False, fault=None)
    assert w.disengage and not w.reset and w.target


def test_one_refit_at_a_time():
    assert not widget_states(
        holds_control=True, engaged=False, estop=False, fault=None, fitting=True
    ).method


def test_method_choices_follow_what_mapping_offers():
    assert method_choices(("diff", "rdiff", "tadiff", "kabsch")) == (
        ("diff", "DIFF"),
        ("rdiff", "R-DIFF"),
        ("tadiff", "TA-DIFF"),
    )
    full = method_choices(("auto", "tps", "cdiff", "tadiff", "rdiff", "diff"))
    assert [m for m, _ in full] == ["diff", "rdiff", "tadiff", "cdiff", "auto"]
    assert method_from_label("R-DIFF", full) == "rdiff"
    with pytest.raises(KeyError, match="method"):
        method_from_label("Kabsch", full)
    assert label_of("tadiff") == "TA-DIFF" and label_of("tps") == "tps"
