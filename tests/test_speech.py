"""Spoken and written commands (thesis 5.1.1): the grammar, the engine carrying them out with
the pointing of the moment, the `speech` scenario, and `pointctl say` against a daemon."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pointd.core.engine import CommandError
from pointd.core.speech import NotUnderstood, parse
from pointd.sim import modalities
from pointd.sim.runner import run_scenario
from pointd.sim.scenarios import World

# ------------------------------------------------------------------------------ grammar


@pytest.mark.parametrize(
    ("text", "verb", "arg"),
    [
        ("You!", "select", 0),
        ("you", "select", 0),
        ("You and another 2!", "select", 2),
        ("You and another two!", "select", 2),
        ("robot, you and 3 more", "select", 3),
        ("Number 3!", "number", "3"),
        ("Number seven", "number", "7"),
        ("Go there!", "go_there", None),
        ("Hey drone, go over there please", "go_there", None),
        ("Go 2.5 meters in this direction!", "go_distance", 2.5),
        ("go two metres this way", "go_distance", 2.0),
        ("Go 1,5 m in this direction", "go_distance", 1.5),
        ("Land!", "land", None),
        ("STOP!", "stop", None),
    ],
)
def test_thesis_utterances_parse(text, verb, arg):
    u = parse(text)
    assert u.verb == verb
    if verb == "select":
        assert u.count == arg
    elif verb == "number":
        assert u.robot == arg
    elif verb == "go_distance":
        assert u.distance_m == pytest.approx(arg)


@pytest.mark.parametrize(
    ("text", "understood", "expected"),
    [
        ("You and another banana!", "you and another", "a whole number"),
        ("You and another 0", "you and another", "a whole number"),
        ("Go 3 parsecs in this direction", "go 3", "'meters'"),
        ("Land on the moon", "land", "the end, not 'on the moon'"),
        ("Fly to the moon", "", ""),
        ("", "", ""),
    ],
)
def test_unknown_phrases_say_what_was_understood(text, understood, expected):
    with pytest.raises(NotUnderstood) as exc:
        parse(text)
    assert exc.value.understood == understood
    assert exc.value.expected == expected
    msg = str(exc.value)
    assert msg.startswith("not understood")
    assert "You and another 2!" in msg  # it says what one could say instead
    if understood:
        assert f"understood {understood!r}" in msg
    else:
        assert "understood nothing" in msg


@given(st.text(max_size=60))
def test_any_text_parses_or_is_refused_cleanly(text):
    try:
        u = parse(text)
    except NotUnderstood as exc:
        assert str(exc).startswith("not understood")
    else:
        assert u.verb in ("select", "number", "go_there", "go_distance", "land", "stop")


def test_non_text_is_refused():
    with pytest.raises(NotUnderstood):
        parse(None)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ engine


def _hovering_world(seed: int = 0) -> World:
    """The speech scenario's world with all three robots up, the person's arm settled on cf2."""
    w = World(modalities.speech(), seed=seed)
    w.person.press(0.1)
    for _ in range(400):
        w.step()
        if all(w.state(n) == "autonomous" for n in w.robots):
            break
    assert all(w.state(n) == "autonomous" for n in w.robots)
    w.person.point_at(w.robot_h("cf2"))
    _run(w, 1.5)
    return w


def _run(w: World, seconds: float) -> None:
    for _ in range(int(seconds * 50)):
        w.step()


def _say(w: World, text: str) -> dict:
    return w.engine.command("say", {"text": text}, w.t)


def test_you_selects_the_pointed_robot_and_lights_it():
    w = _hovering_world()
    reply = _say(w, "You!")
    assert reply["selected"] == ["cf2"]
    w.step()
    assert w.robots["cf2"].led.rgb == (160, 0, 255)  # purple, thesis 6.1
    assert w.robots["cf1"].led.rgb != (160, 0, 255)
    assert w.engine.snapshot(w.t)["voice"]["selected"] == {"participant": ["cf2"]}


def test_pointing_must_be_fresh_when_the_words_were_spoken():
    """A recognizer's text arrives after the speech, and a busy loop may run it before newer
    samples: pointing fresh at the time of speaking counts, pointing older than that does not."""
    w = _hovering_world()
    late = w.t + 0.3  # the command runs 0.3 s after the last sample the engine saw
    with pytest.raises(CommandError, match="no fresh pointing"):
        w.engine.command("say", {"text": "You!"}, late)
    reply = w.engine.command("say", {"text": "You!", "spoken_s_ago": 0.3}, late)
    assert reply["selected"] == ["cf2"]
    with pytest.raises(CommandError, match="no fresh pointing"):  # spoken before the last sample
        w.engine.command("say", {"text": "You!", "spoken_s_ago": 0.1}, w.t + 1.0)
    for bad in (-0.1, 2.5, "0.3", True, None):
        with pytest.raises(CommandError, match="spoken_s_ago: seconds since the words"):
            w.engine.command("say", {"text": "You!", "spoken_s_ago": bad}, w.t)


def test_you_and_another_n_takes_the_nearest_and_refuses_too_many():
    w = _hovering_world()
    assert _say(w, "You and another 1!")["selected"] == ["cf2", "cf3"]  # cf3 is 1.2 m away, cf1 1.7
    with pytest.raises(CommandError, match="only 2 other robot"):
        _say(w, "You and another 3!")


def test_you_refuses_when_pointing_at_no_robot():
    w = _hovering_world()
    w.person.point_at(np.array([-2.0, 2.0, 1.0]))  # behind the user's left: nothing there
    _run(w, 1.5)
    with pytest.raises(CommandError, match="no robot within 20 deg"):
        _say(w, "You!")
    assert w.engine.snapshot(w.t)["voice"]["selected"] == {}


def test_go_there_needs_a_selection_and_a_floor_spot():
    w = _hovering_world()
    with pytest.raises(CommandError, match="nothing selected"):
        _say(w, "Go there!")
    _say(w, "You!")
    w.person.point_at(np.array([3.0, 0.0, 3.0]))  # up in the air: no floor under the ray
    _run(w, 1.5)
    with pytest.raises(CommandError, match="above the horizon"):
        _say(w, "Go there!")


def test_go_distance_moves_along_the_pointed_heading_and_stop_holds():
    w = _hovering_world()
    _say(w, "Number 2!")
    start = w.robot_h("cf2").copy()
    reply = _say(w, "Go 1 meter in this direction!")
    goal = np.array(reply["goals"]["cf2"])
    heading = (w.robot_h("cf2") - np.array([0, 0, 0]))[:2]
    # the pointed heading is toward cf2 (from the user): the goal is 1 m further out
    assert np.linalg.norm(goal[:2] - start[:2]) == pytest.approx(1.0, abs=0.02)  # engine pose vs true
    assert np.dot(goal[:2] - start[:2], heading) > 0.9 * np.linalg.norm(heading)
    _run(w, 0.4)
    moved = float(np.linalg.norm(w.robot_h("cf2") - start))
    assert moved > 0.05
    _say(w, "Stop!")
    _run(w, 2.0)  # it brakes (the simulated vehicle overshoots a little and comes back)
    held = w.robot_h("cf2").copy()
    _run(w, 1.0)
    assert np.linalg.norm(w.robot_h("cf2") - held) < 0.02  # it holds, short of the goal
    assert np.linalg.norm(held - goal) > 0.2
    assert w.engine.snapshot(w.t)["voice"]["moves"] == {}


def test_number_refuses_an_unknown_robot():
    w = _hovering_world()
    with pytest.raises(CommandError, match="no robot answer"):
        _say(w, "Number 9!")


def test_a_selected_robot_taken_by_engagement_leaves_the_selection():
    w = _hovering_world()
    _say(w, "You and another 1!")
    w.engine.command("engage", {"robot": "cf3"}, w.t)
    w.step()
    assert w.engine.snapshot(w.t)["voice"]["selected"] == {"participant": ["cf2"]}


# ------------------------------------------------------------------------------ scenario


def test_speech_scenario_end_to_end():
    res = run_scenario("speech", seed=3)
    assert res["completed"], res["failure"]
    assert res["unknown_phrase_refused"]
    assert res["selected"] == ["cf2", "cf3"]
    assert res["others_hovering"]  # cf1 was never told anything
    # the model body's bias puts the pointed floor spot off the true one by some decimetres
    assert res["group_centre_error_m"] < 0.5
    assert all(x <= 0.1 for x in res["utterance_to_action_s"])
