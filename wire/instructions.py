"""LMDrive-style instruction set as data: 65 instruction ids (0–64), 8 paraphrases each.

The id ranges follow LMDrive's table (``reference/lmdrive.md``); the paraphrases are our own,
written in LMDrive's style. Importable without torch (the simulator phrases route instructions
with it, the tokenizer trains on :func:`all_texts`).

Each :class:`Instruction` has

* ``id`` (0–64) and a unique ``name``, e.g. ``"intersection_left_distance"``;
* a ``kind`` shared by the plain and the "± distance" variant of one manoeuvre, e.g.
  ``"intersection_left"`` → ids (4, 7); :func:`ids_for` looks kinds up, :func:`id_for` picks the
  variant;
* a ``group`` (``"turn"``, ``"intersection"``, ``"traffic_light"``, ``"t_junction"``,
  ``"roundabout"``, ``"two_step"``, ``"lane_change"``, ``"follow"``, ``"keep_straight"``,
  ``"highway"``, ``"notice"``, ``"command"``) and a ``direction`` where one applies;
* ``args``: the placeholders it takes. The only argument is ``x``, a distance in metres,
  written ``[x]`` in the paraphrases (LMDrive's notation) and rendered as a whole number.

Layout: 0–3 turn left/right (± in [x] m); 4–9 next intersection left/right/straight, then the
same three with a distance; 10–15 traffic light and 16–21 T-junction likewise; 22–24 roundabout
exits 1/2/3; 25–33 two-step combinations (first, second) over (left, right, straight) in that
order; 34–37 lane change left/right (± distance); 38–41 follow the road / the highway, then the
same two with a distance; 42–45 keep straight, keep straight for [x] m, keep straight until the
next intersection (± distance); 46–49 enter highway left/right, exit highway left/right;
50–59 notices; 60–64 start driving, slow down, stop, drive freely, go to a point [x] m ahead.
"""
from __future__ import annotations

import math
import random
import re
from dataclasses import dataclass
from typing import Any, Iterable

__all__ = [
    "Instruction", "INSTRUCTIONS", "NUM_INSTRUCTIONS", "NUM_PARAPHRASES", "ARG_UNITS",
    "REPRESENTATIVE_DISTANCES", "get", "render", "all_texts", "is_notice", "ids_for", "id_for",
    "kinds", "notice_ids", "is_misleading_candidate",
]

NUM_INSTRUCTIONS = 65
NUM_PARAPHRASES = 8
ARG_UNITS = {"x": "meters"}
REPRESENTATIVE_DISTANCES = (10, 25, 50, 100)
_PLACEHOLDER = re.compile(r"\[([a-z_]+)\]")


@dataclass(frozen=True)
class Instruction:
    id: int
    name: str                      # unique, e.g. "turn_left_distance"
    kind: str                      # shared by the ± distance variants, e.g. "turn_left"
    group: str
    paraphrases: tuple[str, ...]   # 8 templates with "[x]" placeholders
    args: tuple[str, ...] = ()     # placeholder names, e.g. ("x",)
    direction: str | None = None   # "left" / "right" / "straight" / "left_then_right" / ...
    notice: bool = False

    @property
    def is_notice(self) -> bool:
        return self.notice


# ---------------------------------------------------------------------------------------------
# Paraphrase templates. "{d}" is the direction word ("left" / "right"); "[x]" is the distance.
# ---------------------------------------------------------------------------------------------
_TURN = [
    "Proceed ahead and make a {d} turn.", "Turn {d}.", "Make a {d} turn up ahead.",
    "Go {d} at the upcoming turn.", "Hang a {d} ahead.", "Please turn to the {d}.",
    "Take the next {d}.", "Steer {d} at the turn ahead.",
]
_TURN_X = [
    "Turn {d} in [x] meters.", "In [x] meters, make a {d} turn.", "Drive [x] meters, then turn {d}.",
    "After [x] meters, take a {d}.", "Make a {d} turn [x] meters ahead.",
    "Continue for [x] meters and then go {d}.", "Go {d} after [x] meters.",
    "Keep going [x] meters and hang a {d}.",
]
_INTERSECTION = [
    "Next intersection, turn {d}.", "Turn {d} at the next intersection.",
    "At the upcoming intersection, make a {d}.", "Take a {d} at the next crossroads.",
    "When you reach the intersection, go {d}.", "Make a {d} turn at the next junction.",
    "Go {d} at the coming intersection.", "At the next crossing, turn to the {d}.",
]
_INTERSECTION_STRAIGHT = [
    "Next intersection, go straight.", "Go straight through the next intersection.",
    "At the upcoming intersection, keep going straight.",
    "Drive straight across the next crossroads.",
    "When you reach the intersection, continue straight.",
    "Head straight on at the next junction.", "Proceed straight through the coming intersection.",
    "At the next crossing, carry straight on.",
]
_INTERSECTION_X = [
    "At the intersection in [x] meters, turn {d}.", "Turn {d} at the intersection [x] meters ahead.",
    "In [x] meters, make a {d} at the intersection.",
    "The intersection is [x] meters away; turn {d} there.",
    "Drive [x] meters to the intersection, then go {d}.",
    "After [x] meters, take a {d} at the crossroads.",
    "Make a {d} turn at the junction [x] meters ahead.",
    "Go {d} at the intersection coming up in [x] meters.",
]
_INTERSECTION_STRAIGHT_X = [
    "At the intersection in [x] meters, go straight.",
    "Go straight through the intersection [x] meters ahead.",
    "In [x] meters, keep straight at the intersection.",
    "The intersection is [x] meters away; go straight across it.",
    "Drive [x] meters to the intersection, then continue straight.",
    "After [x] meters, carry straight on at the crossroads.",
    "Head straight through the junction [x] meters ahead.",
    "Proceed straight at the intersection coming up in [x] meters.",
]
_LIGHT = [
    "Take a {d} at the next light.", "Turn {d} at the traffic light.",
    "At the next traffic light, make a {d}.", "Go {d} when you reach the traffic light.",
    "Make a {d} turn at the upcoming light.", "Hang a {d} at the next signal.",
    "At the light ahead, turn to the {d}.", "Turn {d} once you get to the traffic signal.",
]
_LIGHT_STRAIGHT = [
    "Go straight at the next light.", "Continue straight through the traffic light.",
    "At the next traffic light, keep going straight.",
    "Drive straight on when you reach the traffic light.",
    "Proceed straight past the upcoming light.", "Head straight through the next signal.",
    "At the light ahead, carry straight on.", "Keep straight once you get to the traffic signal.",
]
_LIGHT_X = [
    "Take a {d} at the traffic light in [x] meters.", "Turn {d} at the light [x] meters ahead.",
    "In [x] meters, make a {d} at the traffic light.",
    "The traffic light is [x] meters away; turn {d} there.",
    "Drive [x] meters to the light, then go {d}.",
    "After [x] meters, hang a {d} at the signal.",
    "Make a {d} turn at the traffic signal [x] meters ahead.",
    "Go {d} at the light coming up in [x] meters.",
]
_LIGHT_STRAIGHT_X = [
    "Go straight at the traffic light in [x] meters.",
    "Continue straight through the light [x] meters ahead.",
    "In [x] meters, keep straight at the traffic light.",
    "The traffic light is [x] meters away; go straight through it.",
    "Drive [x] meters to the light, then carry straight on.",
    "After [x] meters, proceed straight past the signal.",
    "Head straight through the traffic signal [x] meters ahead.",
    "Keep going straight at the light coming up in [x] meters.",
]
_T = [
    "Next T, hang a {d}.", "Turn {d} at the T-junction.", "At the upcoming T-intersection, go {d}.",
    "When the road ends at the T, turn {d}.", "Make a {d} at the next T-junction.",
    "Take a {d} where the road meets the T.", "At the T ahead, make a {d} turn.",
    "Go {d} at the coming T-junction.",
]
_T_STRAIGHT = [
    "Next T, keep straight.", "Go straight past the T-junction.",
    "At the upcoming T-intersection, continue straight.",
    "Stay on the main road straight through the T.", "Drive straight on at the next T-junction.",
    "Keep going straight where the side road joins at the T.", "At the T ahead, carry straight on.",
    "Proceed straight through the coming T-junction.",
]
_T_X = [
    "At the T-junction in [x] meters, hang a {d}.", "Turn {d} at the T [x] meters ahead.",
    "In [x] meters, make a {d} at the T-junction.",
    "The T-intersection is [x] meters away; go {d} there.",
    "Drive [x] meters to the T, then turn {d}.", "After [x] meters, take a {d} at the T-junction.",
    "Make a {d} turn at the T-intersection [x] meters ahead.",
    "Go {d} at the T coming up in [x] meters.",
]
_T_STRAIGHT_X = [
    "At the T-junction in [x] meters, keep straight.", "Go straight past the T [x] meters ahead.",
    "In [x] meters, continue straight at the T-junction.",
    "The T-intersection is [x] meters away; stay straight through it.",
    "Drive [x] meters to the T, then carry straight on.",
    "After [x] meters, proceed straight at the T-junction.",
    "Drive straight on at the T-intersection [x] meters ahead.",
    "Keep going straight at the T coming up in [x] meters.",
]
_ROUNDABOUT = [  # "{o}" ordinal word, "{n}" exit number word
    "Depart at the {o} exit on the roundabout.", "Take the {o} exit at the roundabout.",
    "At the roundabout, leave by the {o} exit.",
    "Enter the roundabout and exit at the {o} turn-off.", "Use the {o} exit of the roundabout.",
    "Go around the roundabout and take exit {n}.",
    "When you reach the roundabout, get off at the {o} exit.",
    "Leave the roundabout at the {o} opportunity.",
]
# Two-step combinations: per direction a bare word, a verb phrase and a "take a ..." phrase.
_STEP_WORDS = {
    "left": ("left", "turn left", "take a left", "make a left"),
    "right": ("right", "turn right", "take a right", "make a right"),
    "straight": ("straight", "go straight", "keep straight", "continue straight"),
}
_TWO_STEP = [  # {a*}: first step, {b*}: second step; 0 bare, 1 verb, 2 take, 3 make
    "{a0}, then {b0}.", "First {a1}, then {b1}.", "{a2} and afterwards {b2}.",
    "{a1} at the first junction and {b1} at the second.", "{a3} now, and {b3} after that.",
    "Two moves ahead: {a0} first, {b0} next.",
    "{a1}, and then {b1} at the following intersection.",
    "Head {a0} at the next intersection, then {b0} at the one after.",
]
_LANE = [
    "Switch to {d} lane.", "Change to the {d} lane.", "Move over into the {d} lane.",
    "Merge into the lane on your {d}.", "Shift one lane to the {d}.",
    "Please change lanes to the {d}.", "Get into the {d} lane.", "Slide over to the {d} lane.",
]
_LANE_X = [
    "Switch to the {d} lane in [x] meters.", "In [x] meters, change to the {d} lane.",
    "Move into the {d} lane within [x] meters.",
    "After [x] meters, merge into the lane on your {d}.",
    "Drive [x] meters, then shift one lane to the {d}.", "Change lanes to the {d} [x] meters ahead.",
    "Get into the {d} lane once you have gone [x] meters.",
    "Within the next [x] meters, slide over to the {d} lane.",
]
_FOLLOW = [  # "{r}": "road" / "highway"; "{this}": "this road" / "the highway"
    "Follow the {r}.", "Keep following {this}.", "Stay on {cur}.", "Continue along the {r}.",
    "Just follow the {r} ahead.", "Drive on along {this}.", "Keep to the {r} you are on.",
    "Carry on following the {r}.",
]
_FOLLOW_X = [
    "Follow the {r} for [x] meters.", "Keep following {this} for [x] meters.",
    "Stay on {cur} for the next [x] meters.", "Proceed along the {r} for [x] meters.",
    "Drive [x] meters along {this}.", "Follow {this} for another [x] meters.",
    "Keep to the {r} you are on for [x] meters.", "Carry on down the {r} for [x] meters.",
]
_KEEP_STRAIGHT = [
    "Maintain your current course.", "Keep going straight.", "Go straight ahead.",
    "Continue straight on.", "Drive straight.", "Stay on a straight course.",
    "Keep heading straight.", "Carry straight on down the road.",
]
_KEEP_STRAIGHT_X = [
    "Keep going straight for [x] meters.", "Go straight ahead for [x] meters.",
    "Continue straight on for the next [x] meters.", "Drive straight for [x] meters.",
    "Maintain your current course for [x] meters.", "Hold a straight course for [x] meters.",
    "Keep heading straight for another [x] meters.", "Proceed straight for [x] meters.",
]
_KEEP_TO_INTERSECTION = [
    "Keep going straight until the next intersection.",
    "Go straight ahead until you reach the intersection.",
    "Continue straight on up to the next intersection.", "Drive straight until the next junction.",
    "Maintain your current course until the next intersection.",
    "Stay straight until you get to the intersection.",
    "Keep heading straight as far as the next crossroads.",
    "Proceed straight until the upcoming intersection.",
]
_KEEP_TO_INTERSECTION_X = [
    "Keep going straight until the intersection in [x] meters.",
    "Go straight ahead to the intersection [x] meters away.",
    "Continue straight on for [x] meters, up to the next intersection.",
    "Drive straight until the junction [x] meters ahead.",
    "Maintain your current course until the intersection [x] meters ahead.",
    "Stay straight for [x] meters until you reach the intersection.",
    "Keep heading straight to the crossroads [x] meters ahead.",
    "Proceed straight until the intersection coming up in [x] meters.",
]
_ENTER_HIGHWAY = [
    "Veering to the {d}, prepare to enter the highway.", "Bear {d} to get onto the highway.",
    "Take the ramp on the {d} to enter the highway.", "Keep {d} and join the highway.",
    "Enter the highway by veering {d}.", "Use the {d}-hand ramp onto the highway.",
    "Move to the {d} and merge onto the highway.", "Get on the highway via the {d} side.",
]
_EXIT_HIGHWAY = [
    "Veering to the {d}, prepare to exit the highway.", "Bear {d} to leave the highway.",
    "Take the exit ramp on the {d}.", "Keep {d} and get off the highway.",
    "Exit the highway by veering {d}.", "Use the {d}-hand off-ramp to leave the highway.",
    "Move to the {d} and take the highway exit.", "Leave the highway via the {d} side.",
]
_NOTICES: list[tuple[str, list[str]]] = [
    ("pedestrian", [
        "Please watch out for the pedestrian up ahead.",
        "Be careful, there is a pedestrian ahead.", "Watch for people crossing the road.",
        "A pedestrian is crossing ahead; be ready to stop.",
        "Mind the pedestrian in front of you.", "Look out, someone is walking onto the road.",
        "Pay attention to the pedestrian ahead.", "Caution: pedestrian on the road ahead.",
    ]),
    ("bicycle", [
        "Please watch out for the bicycle up ahead.", "Be careful, there is a cyclist ahead.",
        "Watch for the bike on the road.", "A bicycle is crossing ahead; be ready to stop.",
        "Mind the cyclist in front of you.", "Look out, a bicycle is coming onto the road.",
        "Pay attention to the bicycle ahead.", "Caution: cyclist on the road ahead.",
    ]),
    ("abrupt_stop", [
        "Watch out, the car ahead is braking suddenly.",
        "Be careful, the vehicle in front stopped abruptly.",
        "The car in front is slamming on its brakes.", "Caution: sudden stop ahead.",
        "Be ready to brake, the vehicle ahead has stopped.",
        "Mind the car ahead, it is stopping abruptly.",
        "Look out for the vehicle braking hard in front of you.",
        "Please keep your distance, the car ahead stopped suddenly.",
    ]),
    ("red_light_runner", [
        "Watch out for the vehicle running the red light.",
        "Be careful, a car is running the red light.",
        "A vehicle is speeding through the red light ahead.",
        "Caution: a car ahead is ignoring the red light.",
        "Look out, someone is jumping the red light.",
        "Mind the vehicle crossing against the red light.",
        "Be ready to stop, a car is running the light.",
        "Pay attention to the car that just ran the red light.",
    ]),
    ("rough_road", [
        "Be careful, the road ahead is rough.", "Watch out for the bumpy road ahead.",
        "The road surface ahead is uneven; slow down.", "Caution: rough road ahead.",
        "Drive carefully over the rough patch ahead.", "Mind the potholes on the road ahead.",
        "Expect a bumpy ride on the road ahead.",
        "Please take care, the road is in poor condition ahead.",
    ]),
    ("tunnel", [
        "You are about to enter a tunnel.", "A tunnel is coming up ahead.",
        "Be careful, we are entering a tunnel.", "Caution: tunnel ahead.",
        "Get ready, the road goes into a tunnel.",
        "Watch the lighting change, a tunnel is ahead.",
        "There is a tunnel up ahead; drive carefully.", "Heads up, entering the tunnel soon.",
    ]),
    ("red_light", [
        "The traffic light ahead is red; please stop.", "Red light ahead, prepare to stop.",
        "Caution: the light has turned red.", "Stop at the red light.",
        "Watch out, the signal ahead is red.", "The light is red, so wait at the line.",
        "Please halt for the red light ahead.", "Be ready to stop, the traffic light is red.",
    ]),
    ("green_light", [
        "The traffic light ahead is green; you may go.", "Green light ahead, proceed with care.",
        "The light has turned green.", "The signal is green, go ahead.",
        "It is a green light, you can continue.", "The light is green, so move on through.",
        "Please proceed, the traffic light is green.", "Green signal ahead; keep driving.",
    ]),
    ("yellow_light", [
        "The traffic light ahead is yellow; prepare to stop.", "Yellow light ahead, slow down.",
        "Caution: the light has turned yellow.", "The signal is yellow, get ready to stop.",
        "Watch out, the light is about to turn red.", "The light is yellow, so ease off.",
        "Please slow down for the yellow light ahead.", "Be careful, the traffic light is amber.",
    ]),
    ("stop_sign", [
        "There is a stop sign ahead; come to a full stop.", "Stop sign ahead, prepare to stop.",
        "Caution: stop sign coming up.", "Please stop at the stop sign.",
        "Watch out for the stop sign ahead.", "Halt at the stop sign, then continue.",
        "Be ready to stop, there is a stop sign.", "Mind the stop sign at the junction ahead.",
    ]),
]
_COMMANDS: list[tuple[str, tuple[str, ...], list[str]]] = [
    ("start_driving", (), [
        "Start driving.", "Please get moving.", "You can start driving now.",
        "Go ahead and pull away.", "Begin driving forward.", "Set off now.",
        "Move off when you are ready.", "Let's get going.",
    ]),
    ("slow_down", (), [
        "Slow down.", "Please reduce your speed.", "Ease off the accelerator.",
        "Drive more slowly.", "Take it slower, please.", "Decrease your speed now.",
        "Bring your speed down a little.", "Please slow the car down.",
    ]),
    ("stop", (), [
        "Please halt your vehicle immediately.", "Stop the car.", "Come to a stop now.",
        "Bring the vehicle to a halt.", "Stop right here.", "Pull up and stop.",
        "Please stop driving.", "Halt now.",
    ]),
    ("drive_freely", (), [
        "Drive freely.", "Go wherever you like.", "Feel free to drive around.",
        "Just drive, no particular destination.", "Cruise around freely.",
        "You may drive anywhere you want.", "Drive on as you see fit.",
        "Roam freely along the roads.",
    ]),
    ("go_to_point", ("x",), [
        "Drive to the point [x] meters ahead.", "Go to the spot [x] meters in front of you.",
        "Head for the point [x] meters away.", "Move forward to the location [x] meters ahead.",
        "Make your way to the point [x] meters down the road.",
        "Proceed to the target [x] meters ahead.", "Drive [x] meters to reach the point ahead.",
        "Get to the marked point [x] meters ahead.",
    ]),
]


def _capitalise(text: str) -> str:
    return text[:1].upper() + text[1:]


def _build() -> tuple[Instruction, ...]:
    rows: list[Instruction] = []

    def add(kind: str, group: str, templates: Iterable[str], direction: str | None = None,
            distance: bool = False, notice: bool = False, name: str | None = None,
            **fmt: str) -> None:
        texts = tuple(_capitalise(t.format(**fmt)) if fmt else t for t in templates)
        if name is None:
            name = kind + ("_distance" if distance else "")
        rows.append(Instruction(
            id=len(rows), name=name, kind=kind, group=group,
            paraphrases=texts, args=("x",) if distance else (), direction=direction,
            notice=notice))

    lr = ("left", "right")
    lrs = ("left", "right", "straight")
    for d in lr:                                                          # 0–1
        add(f"turn_{d}", "turn", _TURN, d, d=d)
    for d in lr:                                                          # 2–3
        add(f"turn_{d}", "turn", _TURN_X, d, distance=True, d=d)
    for group, plain, straight, plain_x, straight_x in (
            ("intersection", _INTERSECTION, _INTERSECTION_STRAIGHT, _INTERSECTION_X,
             _INTERSECTION_STRAIGHT_X),                                   # 4–9
            ("traffic_light", _LIGHT, _LIGHT_STRAIGHT, _LIGHT_X, _LIGHT_STRAIGHT_X),  # 10–15
            ("t_junction", _T, _T_STRAIGHT, _T_X, _T_STRAIGHT_X)):       # 16–21
        for distance, lr_t, st_t in ((False, plain, straight), (True, plain_x, straight_x)):
            for d in lrs:
                templates = st_t if d == "straight" else lr_t
                add(f"{group}_{d}", group, templates, d, distance=distance, d=d)
    for n, (ordinal, word) in enumerate((("first", "one"), ("second", "two"),
                                         ("third", "three")), start=1):  # 22–24
        add(f"roundabout_exit_{n}", "roundabout", _ROUNDABOUT, f"exit_{n}", o=ordinal, n=word)
    for a in lrs:                                                         # 25–33
        for b in lrs:
            fmt = {f"a{i}": w for i, w in enumerate(_STEP_WORDS[a])}
            fmt.update({f"b{i}": w for i, w in enumerate(_STEP_WORDS[b])})
            add(f"{a}_then_{b}", "two_step", _TWO_STEP, f"{a}_then_{b}", **fmt)
    for distance, templates in ((False, _LANE), (True, _LANE_X)):        # 34–37
        for d in lr:
            add(f"lane_change_{d}", "lane_change", templates, d, distance=distance, d=d)
    for distance, templates in ((False, _FOLLOW), (True, _FOLLOW_X)):    # 38–41
        for road, this, cur in (("road", "this road", "the current road"),
                                ("highway", "the highway", "the highway")):
            add(f"follow_{road}", "follow", templates, "straight", distance=distance,
                r=road, this=this, cur=cur)
    add("keep_straight", "keep_straight", _KEEP_STRAIGHT, "straight")                 # 42
    add("keep_straight", "keep_straight", _KEEP_STRAIGHT_X, "straight", distance=True)  # 43
    add("keep_straight_to_intersection", "keep_straight", _KEEP_TO_INTERSECTION,
        "straight")                                                                   # 44
    add("keep_straight_to_intersection", "keep_straight", _KEEP_TO_INTERSECTION_X,
        "straight", distance=True)                                                    # 45
    for verb, templates in (("enter", _ENTER_HIGHWAY), ("exit", _EXIT_HIGHWAY)):  # 46–49
        for d in lr:
            add(f"{verb}_highway_{d}", "highway", templates, d, d=d)
    for what, templates in _NOTICES:                                      # 50–59
        add(f"notice_{what}", "notice", templates, notice=True)
    for kind, args, templates in _COMMANDS:                              # 60–64
        add(kind, "command", templates, distance=bool(args), name=kind)
    return tuple(rows)


INSTRUCTIONS: tuple[Instruction, ...] = _build()


def _self_check() -> None:
    assert len(INSTRUCTIONS) == NUM_INSTRUCTIONS, len(INSTRUCTIONS)
    names = set()
    for ins in INSTRUCTIONS:
        assert ins.name not in names, ins.name
        names.add(ins.name)
        assert len(ins.paraphrases) == NUM_PARAPHRASES, ins.name
        assert len(set(ins.paraphrases)) == NUM_PARAPHRASES, ins.name
        for text in ins.paraphrases:
            assert set(_PLACEHOLDER.findall(text)) == set(ins.args), (ins.name, text)
            assert "{" not in text and "}" not in text, (ins.name, text)


_self_check()
_BY_KIND: dict[str, tuple[int, ...]] = {}
for _ins in INSTRUCTIONS:
    _BY_KIND[_ins.kind] = _BY_KIND.get(_ins.kind, ()) + (_ins.id,)
del _ins


def _check_id(instruction_id: Any) -> int:
    if isinstance(instruction_id, bool) or not isinstance(instruction_id, int):
        raise ValueError(f"instruction_id: must be an integer, got {instruction_id!r}")
    if not 0 <= instruction_id < NUM_INSTRUCTIONS:
        raise ValueError(
            f"instruction_id: {instruction_id} out of range [0, {NUM_INSTRUCTIONS - 1}]")
    return instruction_id


def get(instruction_id: int) -> Instruction:
    """The :class:`Instruction` for an id (ValueError naming ``instruction_id`` if invalid)."""
    return INSTRUCTIONS[_check_id(instruction_id)]


def is_notice(instruction_id: int) -> bool:
    return get(instruction_id).notice


def notice_ids() -> tuple[int, ...]:
    return tuple(i.id for i in INSTRUCTIONS if i.notice)


def kinds() -> tuple[str, ...]:
    """All kinds, in id order."""
    return tuple(_BY_KIND)


def ids_for(kind: str) -> tuple[int, ...]:
    """Ids of a kind, plain variant first: ``ids_for("intersection_left") == (4, 7)``."""
    try:
        return _BY_KIND[kind]
    except (KeyError, TypeError):
        raise ValueError(f"kind: unknown instruction kind {kind!r}") from None


def id_for(kind: str, distance: bool = False) -> int:
    """The id of ``kind`` with (``distance=True``) or without an ``[x]`` distance argument."""
    for i in ids_for(kind):
        if bool(INSTRUCTIONS[i].args) == bool(distance):
            return i
    variant = "with" if distance else "without"
    raise ValueError(f"distance: kind {kind!r} has no variant {variant} a distance")


# Manoeuvres a misleading instruction can be drawn from (an impossible turn or lane change).
_MISLEADING_GROUPS = ("turn", "intersection", "traffic_light", "t_junction", "lane_change")


def is_misleading_candidate(instruction_id: int) -> bool:
    """True for left/right turns and lane changes (LMDrive's misleading-instruction pool)."""
    ins = get(instruction_id)
    return ins.group in _MISLEADING_GROUPS and ins.direction in ("left", "right")


def _format_arg(name: str, value: Any) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        try:  # numpy scalars and the like
            value = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"{name}: must be a number of {ARG_UNITS.get(name, 'units')}, "
                             f"got {value!r}") from None
    if not math.isfinite(value) or value < 0:
        raise ValueError(f"{name}: must be finite and >= 0, got {value!r}")
    return str(int(round(value)))    # LMDrive writes whole metres


def _pick(ins: Instruction, paraphrase: int | None, rng: Any) -> str:
    if paraphrase is None:
        if rng is None:
            return ins.paraphrases[0]
        if isinstance(rng, random.Random):
            index = rng.randrange(NUM_PARAPHRASES)
        elif hasattr(rng, "integers"):   # numpy.random.Generator
            index = int(rng.integers(NUM_PARAPHRASES))
        else:
            raise ValueError("rng: must be a random.Random or a numpy Generator")
        return ins.paraphrases[index]
    if isinstance(paraphrase, bool) or not isinstance(paraphrase, int) or not (
            0 <= paraphrase < NUM_PARAPHRASES):
        raise ValueError(f"paraphrase: must be an integer in [0, {NUM_PARAPHRASES - 1}], "
                         f"got {paraphrase!r}")
    return ins.paraphrases[paraphrase]


def render(instruction_id: int, paraphrase: int | None = None, rng: Any = None,
           **args: Any) -> str:
    """Render one instruction, filling its placeholders from ``args``.

    ``paraphrase``: index 0–7; if None, drawn uniformly with ``rng`` (``random.Random`` or a
    numpy ``Generator``), or paraphrase 0 when no rng is given (deterministic).
    ``render(7, x=35) == "At the intersection in 35 meters, turn left."``
    Raises ValueError naming the missing / unexpected / invalid argument.
    """
    ins = get(instruction_id)
    for name in ins.args:
        if name not in args:
            raise ValueError(f"{name}: missing argument for instruction {ins.id} ({ins.name}), "
                             f"a distance in {ARG_UNITS[name]}")
    for name in args:
        if name not in ins.args:
            raise ValueError(f"{name}: unexpected argument for instruction {ins.id} ({ins.name})")
    text = _pick(ins, paraphrase, rng)
    values = {name: _format_arg(name, value) for name, value in args.items()}
    return _PLACEHOLDER.sub(lambda m: values[m.group(1)], text)


def all_texts(distances: Iterable[float] = REPRESENTATIVE_DISTANCES) -> list[str]:
    """Every paraphrase of every instruction, rendered once per representative distance where
    it takes one (the tokenizer's training corpus). Deterministic order."""
    distances = tuple(distances)
    texts: list[str] = []
    for ins in INSTRUCTIONS:
        for p in range(NUM_PARAPHRASES):
            if ins.args:
                texts.extend(render(ins.id, p, x=d) for d in distances)
            else:
                texts.append(render(ins.id, p))
    return texts
