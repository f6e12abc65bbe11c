"""The lexicon of the discriminative check: stop words, phrases, synonyms, packaging and polarity words.

Written for LIBERO's vocabulary. Not the default (that needs no word list: see
:mod:`manager.router.alignment`); ``InstructionRouter(lexicon=Lexicon(), threshold=0.75)`` is
the router as tuned on LIBERO, and a team may pass its own lists.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

#: Words that carry no task identity here: articles, politeness, pronouns, and the
#: neutral verbs of "move X to Y" (pick up / put / place / grab ...), which LIBERO uses
#: interchangeably across tasks.
STOPWORDS = frozenset(
    """a an the this that these those it its them they their s
    please kindly could can would will you robot now then just go ahead also
    and of to on onto in into inside at with for from is are be there here
    up down pick put place set move grab take lift drop get carefully gently
    picking putting placing setting moving grabbing taking lifting dropping
    me my your i we""".split()  # noqa: SIM905
)

#: Multi-word phrases rewritten before tokenizing (longest first).
PHRASES: tuple[tuple[str, str], ...] = (
    ("to the right of", "right"),
    ("to the left of", "left"),
    ("on the right side of", "right"),
    ("on the left side of", "left"),
    ("right side of", "right"),
    ("left side of", "left"),
    ("right of", "right"),
    ("left of", "left"),
    ("in front of", "front"),
    ("top of", "on"),
    ("next to", "next"),
    ("close to", "next"),
    ("switch on", "turn"),
    ("power on", "turn"),
    ("turn on", "turn"),
    ("switch off", "off"),
    ("turn off", "off"),
    ("yellow and white", "yellow white"),
    ("white and yellow", "yellow white"),
)

#: Word -> canonical word (applied after stemming).
SYNONYMS: Mapping[str, str] = {
    "cup": "mug",
    "shut": "close",
    "lowest": "bottom",
    "lower": "bottom",
    "upper": "top",
    "uppermost": "top",
    "topmost": "top",
    "center": "middle",
    "centre": "middle",
    "central": "middle",
    "rear": "back",
    "beside": "next",
    "by": "next",
    "near": "next",
    "nearby": "next",
    "adjacent": "next",
    "alongside": "next",
    "two": "both",
    "barbecue": "bbq",
    "barbeque": "bbq",
    "bin": "basket",
    "organizer": "caddy",
    "organiser": "caddy",
    "section": "compartment",
    "slot": "compartment",
    "cupboard": "cabinet",
    "wood": "wooden",
    "cooktop": "stove",
    "stovetop": "stove",
    "burner": "stove",
    "hob": "stove",
    "slide": "push",
    "shove": "push",
    "switch": "turn",
}

#: Packaging nouns: they never contradict a candidate ("the ketchup bottle" is the
#: ketchup) but still count as coverage where the candidate names them.
WEAK_WORDS = frozenset({"bottle", "box", "can", "carton", "jar", "container", "packet", "pack", "tub", "side", "door"})

#: Words that change the goal even when no catalog instruction uses them.
CRITICAL_WORDS = frozenset(
    {
        "off",
        "out",
        "not",
        "no",
        "dont",
        "never",
        "without",
        "remove",
        "away",
        "under",
        "underneath",
        "behind",
        "below",
        "above",
        "left",
        "right",
        "front",
        "back",
        "top",
        "bottom",
        "middle",
        "open",
        "close",
        "empty",
        "unstack",
        "outside",
    }
)


@dataclass(frozen=True)
class Lexicon:
    """The word-level knowledge of the discriminative check (replaceable per deployment)."""

    stopwords: frozenset[str] = STOPWORDS
    phrases: tuple[tuple[str, str], ...] = PHRASES
    synonyms: Mapping[str, str] = field(default_factory=lambda: dict(SYNONYMS))
    weak: frozenset[str] = WEAK_WORDS
    critical: frozenset[str] = CRITICAL_WORDS
