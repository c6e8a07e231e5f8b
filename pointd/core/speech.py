"""Spoken and written commands (thesis 5.1.1): a small grammar for the thesis's utterances.

The thesis matched speech-to-text output against templates; these are they, as a pure
function of the text (typed with `pointctl say`, sent on the bus, or from an offline
recognizer). Each utterance is combined with the pointing ray at the moment it is heard
(pointd.core.modalities carries it out):

* "You!"                        select the robot pointed at (repeat to add robots to a group)
* "You and another N!"          select it and the N robots closest to it
* "Number K!"                   select robot K (its name, or the number its name ends with)
* "Go there!"                   every selected robot to the pointed floor spot (the group keeps
                                its formation: its centre goes there, each robot its height)
* "Go D meters in this direction!"  every selected robot D m along the pointed heading
* "Land!"                       land the selected robots (or the engaged one)
* "Stop!"                       hold position: cancel moves, release an engaged robot

Matching ignores case, punctuation, a leading wake word ("robot", "drone", "hey",
"please", "ok") and a trailing "please"; numbers may be digits or words up to twenty.
Anything else is refused with `NotUnderstood`, whose message says what was understood.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

#: Number words a recognizer may produce instead of digits (Vosk's English models spell them).
NUMBER_WORDS = {
    w: i
    for i, w in enumerate(
        "zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen"
        " fifteen sixteen seventeen eighteen nineteen twenty".split()
    )
} | {"a": 1, "an": 1, "half": 0.5}

WAKE_WORDS = {"robot", "robots", "drone", "drones", "hey", "please", "ok", "okay"}
METRES = {"m", "meter", "meters", "metre", "metres"}

#: The grammar: verb -> token patterns. A slot is "<int>" (a positive integer), "<num>" (a
#: positive real) or "<id>" (a robot number or name); a "a|b" token matches either word.
GRAMMAR: dict[str, tuple[tuple[str, ...], ...]] = {
    "select": (("you",), ("you", "and", "another", "<int>"), ("you", "and", "<int>", "more"),
               ("you", "and", "<int>", "others"), ("you", "and", "<int>", "other")),
    "number": (("number", "<id>"),),
    "go_there": (("go", "there"), ("go", "here"), ("over", "there"), ("go", "over", "there")),
    "go_distance": (("go", "<num>", "<m>", "in", "this", "direction"),
                    ("go", "<num>", "<m>", "this", "way"), ("go", "<num>", "<m>", "that", "way")),
    "land": (("land",), ("land", "now"), ("land", "here")),
    "stop": (("stop",), ("halt",), ("hold", "on"), ("stop", "now")),
}  # fmt: skip

EXAMPLES = (
    "You!",
    "You and another 2!",
    "Number 3!",
    "Go there!",
    "Go 2 meters in this direction!",
    "Land!",
    "Stop!",
)


class NotUnderstood(ValueError):
    """A phrase outside the grammar; `understood` is the longest matched start of a command."""

    def __init__(self, text: str, understood: str, expected: str) -> None:
        self.text = text
        self.understood = understood
        self.expected = expected
        heard = f"heard {text!r}" if text else "heard nothing"
        if understood:
            what = f"understood {understood!r}, then expected {expected}"
        else:
            what = "understood nothing"
        super().__init__(f"not understood: {heard}; {what} (say one of: {', '.join(EXAMPLES)})")


@dataclass(frozen=True)
class Utterance:
    """One understood command: `verb` and its argument (`count`, `robot` or `distance_m`)."""

    verb: str
    text: str
    count: int = 0  # select: how many more robots besides the pointed one
    robot: str | None = None  # number: the robot's number or name as said
    distance_m: float | None = None  # go_distance


def tokens(text: str) -> list[str]:
    """Lower-case words of `text`; decimal numbers stay whole ("1.5"), "2m" splits."""
    text = text.lower().replace("-", " ")
    words = re.findall(r"\d+(?:[.,]\d+)?|[a-z]+", text)
    out = []
    for w in words:
        out.append(w.replace(",", "."))
    while out and out[0] in WAKE_WORDS:
        out.pop(0)
    while out and out[-1] == "please":
        out.pop()
    return out


def _number(word: str) -> float | None:
    if word in NUMBER_WORDS:
        return float(NUMBER_WORDS[word])
    try:
        return float(word)
    except ValueError:
        return None


_SLOT_NAMES = {"<int>": "a whole number", "<num>": "a distance", "<m>": "'meters'",
               "<id>": "a robot number"}  # fmt: skip


def _match(pattern: tuple[str, ...], words: list[str]) -> tuple[int, dict]:
    """How many tokens of `pattern` match the start of `words`, and the slot values."""
    slots: dict = {}
    for i, tok in enumerate(pattern):
        if i >= len(words):
            return i, slots
        w = words[i]
        if tok == "<int>":
            v = _number(w)
            if v is None or v != int(v) or v < 1:
                return i, slots
            slots["count"] = int(v)
        elif tok == "<num>":
            v = _number(w)
            if v is None or not v > 0:
                return i, slots
            slots["distance_m"] = v
        elif tok == "<m>":
            if w not in METRES:
                return i, slots
        elif tok == "<id>":
            v = _number(w)
            slots["robot"] = str(int(v)) if v is not None and v == int(v) else w
        elif w not in tok.split("|"):
            return i, slots
    return len(pattern), slots


def parse(text: str) -> Utterance:
    """The command `text` says; raises NotUnderstood with what was understood otherwise."""
    if not isinstance(text, str):
        raise NotUnderstood("", "", "text")
    words = tokens(text)
    best: tuple[int, str, tuple[str, ...]] = (0, "", ())
    for verb, patterns in GRAMMAR.items():
        for pattern in patterns:
            n, slots = _match(pattern, words)
            if n == len(pattern) == len(words):
                return Utterance(verb, text.strip(), **slots)
            if n > best[0]:
                best = (n, verb, pattern)
    n, _verb, pattern = best
    understood = " ".join(words[:n])
    if n == 0:
        raise NotUnderstood(text.strip(), "", "")
    if n < len(pattern):
        nxt = pattern[n]
        expected = _SLOT_NAMES.get(nxt, repr(nxt))
    else:
        expected = f"the end, not {' '.join(words[n:])!r}"
    raise NotUnderstood(text.strip(), understood, expected)
