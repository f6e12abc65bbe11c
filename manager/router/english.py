"""Closed-class English: the words that never name a task's object, attribute or action.

General English grammar, the same for every robot's task list (nothing here names an
object or an action of one domain): articles, pronouns, auxiliaries, politeness, particles,
the prepositions grouped by the relation they express, number words, and the direction
phrases ("to the right hand side", "leftwards"). Everything else in an instruction is a
content word, which the word check must find in the matched catalog instruction.
"""

from __future__ import annotations

import re

#: Never content: determiners, pronouns, auxiliaries, conjunctions, politeness, fillers,
#: particles and the prepositions that only link ("to the left", "fill it with water").
FUNCTION_WORDS = frozenset(
    """a an the this that these those it its itself them they their there here
    i me my mine we us our you your yours he him his she her one's
    is are am be been being was were do does did done have has had having
    will would can could shall should may might must let lets let's
    please kindly thanks thank pls plz ok okay hey yo now just then also too again already
    go goes going ahead try sure quickly slowly carefully gently softly properly nicely
    need needs want wants like belong belongs
    and or but so as well
    some any all every each other another more much very really quite
    up down over away around along about across through throughout toward towards to at of for with apart
    what which who whom whose where when how
    able using
    u ur thx ta whatever
    whole entire
    s re ll ve d m t""".split()  # noqa: SIM905
)

#: Prepositions and particles that carry a relation, folded to one token per relation
#: ("into" is "in", "off"/"out"/"from" name a source). Multi-word forms first.
RELATIONS: tuple[tuple[str, str], ...] = (
    ("on the top of", "on"),
    ("off the top of", "off"),
    ("from the top of", "off"),
    ("off of the top of", "off"),
    ("to the top of", "on"),
    ("onto the top of", "on"),
    ("according to", "by"),
    ("on top of", "on"),
    ("in front of", "front"),
    ("out of", "off"),
    ("off of", "off"),
    ("next to", "near"),
    ("close to", "near"),
    ("adjacent to", "near"),
    ("in between", "between"),
    ("on to", "on"),
    ("in to", "in"),
)
RELATION_WORDS: dict[str, str] = {
    "on": "on",
    "onto": "on",
    "upon": "on",
    "atop": "on",
    "in": "in",
    "into": "in",
    "inside": "in",
    "within": "in",
    "off": "off",
    "out": "off",
    "from": "off",
    "near": "near",
    "beside": "near",
    "by": "near",
    "alongside": "near",
    "nearby": "near",
    "under": "under",
    "underneath": "under",
    "beneath": "under",
    "below": "under",
    "behind": "behind",
    "between": "between",
    "above": "above",
    "outside": "outside",
}

#: Relations that name where a clause's object comes *from* ("take the bowl off the stove
#: and put it on the plate"): in a clause another clause follows, they are not a goal.
SOURCE_RELATIONS = frozenset({"off"})

#: Direction adverbs and their "-ward(s)" forms: "leftwards" is "left".
_DIRECTION_SUFFIX = re.compile(r"^(left|right|for|back|up|down|in|out|on)wards?$")
_DIRECTION_PHRASE = re.compile(r"\b(left|right)(?: hand)?(?: side)?\b")

NUMBER_WORDS: dict[str, str] = {
    "0": "zero",
    "1": "one",
    "2": "two",
    "3": "three",
    "4": "four",
    "5": "five",
    "6": "six",
    "7": "seven",
    "8": "eight",
    "9": "nine",
    "10": "ten",
    "11": "eleven",
    "12": "twelve",
    "first": "one",
    "second": "two",
    "third": "three",
    "both": "two",
}

#: Degree phrases: "push the red block *a bit* to the left" names the same task.
#: "a little" only where no noun follows ("a little box" is a size).
DEGREE_PHRASES: tuple[str, ...] = ("a little bit", "a tiny bit", "a bit", "a tad", "slightly", "somewhat")
_LITTLE = re.compile(r"\ba little\b(?= (?:to|on|in|off|toward|towards|more|further|left|right|forward|backward)\b|$)")

#: Conversational padding around a command, dropped whole: "when you get a chance",
#: "if you could", "for me", "right now" (a phrase: "right" alone is a direction).
FILLER_PHRASES: tuple[str, ...] = tuple(
    sorted(
        (
            "when you get a chance",
            "when you get a sec",
            "when you get a second",
            "when you get a minute",
            "when you get a moment",
            "when you have a chance",
            "when you have a sec",
            "when you have a second",
            "when you have a minute",
            "when you have a moment",
            "when you can",
            "whenever you can",
            "if you can",
            "if you could",
            "if you would",
            "if possible",
            "if you don t mind",
            "would you mind",
            "do you mind",
            "do me a favor and",
            "do me a favour and",
            "i d like you to",
            "i would like you to",
            "for me",
            "right now",
            "right away",
            "straight away",
            "real quick",
            "at once",
            "as soon as possible",
            "asap",
            "time to",
            "let s",
            "ok so",
            "okay so",
            "alright",
            "all right",
            "cheers",
            "thank you",
            "thanks a lot",
            "hey robot",
            "ok robot",
            "okay robot",
            "robot please",
            "next up",
            "and now",
            "one by one",
            "one at a time",
            "all the way",
            "currently",
        ),
        key=lambda p: -len(p),
    )
)

#: Shorthands and idioms of the words that link: "fill the kettle *w/* water" (normalized
#: "w"), "*full of* water"; "the block *that's in* the drawer" is the block from the drawer.
SHORTHANDS: tuple[tuple[str, str], ...] = (
    ("w", "with"),
    ("full of", "with"),
    # "the block that's in your hand" is held (:data:`HELD_PHRASES`), not taken from the hand
    ("n", "and"),  # texting: "grab the bottle n put it in the basket"
    ("outta", "out of"),
    ("that is in your", "in your"),
    ("that s in your", "in your"),
    # "the block (that is) sitting in the drawer": where it is, as where it comes from
    ("that is sitting in", "from"),
    ("that s sitting in", "from"),
    ("that is lying in", "from"),
    ("that s lying in", "from"),
    ("sitting in", "from"),
    ("lying in", "from"),
    ("sitting inside", "from"),
    ("that is in", "from"),
    ("that s in", "from"),
    ("which is in", "from"),
    ("that is inside", "from"),
    ("that s inside", "from"),
    # abbreviations everyone says for a food, that WordNet lacks
    ("bbq", "barbecue"),
    ("oj", "orange juice"),
    # "spin the block *round* to the right": the British particle of turning, before a direction
    ("round to", "to"),
    ("round towards", "towards"),
    ("round toward", "toward"),
    ("round left", "left"),
    ("round right", "right"),
)

#: Device verbs WordNet lacks as phrasal verbs: "power on the LED" is "turn on the LED"
#: (the particle may follow the object: "power the kettle off").
POWER_VERBS: dict[str, str] = {"on": "on", "up": "on", "off": "off", "down": "off"}

#: Words that only mark the number after them: "aisle *number* five", "aisle *no.* 3", "rack *#*2".
NUMBER_MARKERS = frozenset({"number", "no", "nr", "num"})

#: Position adjectives said as superlatives: "the *highest* shelf" is "the top shelf"
#: (after a determiner only: "lower the box" is a verb).
POSITIONS: dict[str, str] = {
    "highest": "top",
    "uppermost": "top",
    "topmost": "top",
    "upper": "top",
    "lowest": "bottom",
    "lowermost": "bottom",
    "bottommost": "bottom",
    "lower": "bottom",
}

#: What opens and closes a thing: to open "the dishwasher door" is to open the dishwasher.
CLOSURES = frozenset({"door", "doors", "lid", "lids"})
OPENING_VERBS = frozenset(
    {"open", "opens", "opened", "opening", "close", "closes", "closed", "closing", "shut", "shuts", "shutting"}
)

#: British everyday nouns that Princeton WordNet (American English) lacks in that sense or
#: files as another thing ("trolley" only as a tram, "lorry" as a kind of truck), said the
#: American way before anything else reads them, in the catalog and the query alike.
#: Nouns only (not in a verb's place: "tap the screen"); ambiguous ones ("bin": a tote or
#: a trash can) are left out.
BRITISH: dict[str, str] = {
    "aubergine": "eggplant",
    "biscuit": "cookie",
    "bin bag": "trash bag",
    "bin liner": "trash bag",
    "car park": "parking lot",
    "cling film": "plastic wrap",
    "cooker": "stove",
    "cooker hood": "range hood",
    "coriander": "cilantro",
    "cupboard": "cabinet",
    "courgette": "zucchini",
    "crisps": "chips",
    "drawing pin": "thumbtack",
    "dustbin": "trash can",
    "duvet": "comforter",
    "fizzy drink": "soda",
    "flannel": "washcloth",
    "hob": "stove",
    "hoover": "vacuum",
    "jug": "pitcher",
    "kitchen roll": "paper towel",
    "loading bay": "loading dock",
    "lorry": "truck",
    "mobile phone": "cell phone",
    "motorway": "highway",
    "nappy": "diaper",
    "number plate": "license plate",
    "pavement": "sidewalk",
    "pedal bin": "trash can",
    "petrol": "gasoline",
    "postbox": "mailbox",
    "postcode": "zip code",
    "pushchair": "stroller",
    "rubbish": "trash",
    "rubbish bin": "trash can",
    "sellotape": "tape",
    "spanner": "wrench",
    "sticky tape": "tape",
    "sweets": "candy",
    "tap": "faucet",
    "tea towel": "dish towel",
    "tin foil": "aluminum foil",
    "torch": "flashlight",
    "trainers": "sneakers",
    "trolley": "cart",
    "trousers": "pants",
    "tumble dryer": "dryer",
    "wardrobe": "closet",
    "washing up liquid": "dish soap",
    "waste bin": "trash can",
    "windscreen": "windshield",
    "worktop": "counter",
}


#: What a robot says of the object it holds, after that object: "the block *in your
#: gripper*", "the block *you grabbed*" are the block it is holding.
def _longest_first(phrases: tuple[str, ...]) -> tuple[str, ...]:
    """Each "you grabbed" also as "you have grabbed" and "you've grabbed" (normalized "you ve"),
    longest first: "you have grabbed" before "you have"."""
    out = list(phrases)
    for p in phrases:
        head, _, rest = p.partition(" ")
        if head == "you" and rest.split()[0] in PERFECT_PARTICIPLES:
            out += [f"you have {rest}", f"you ve {rest}"]
    return tuple(sorted(dict.fromkeys(out), key=lambda p: -len(p.split())))


#: Participles that take "have" in :data:`HELD_PHRASES` ("you've picked up").
PERFECT_PARTICIPLES = frozenset({"grabbed", "picked", "taken", "grasped", "lifted", "gripped", "got", "just"})

HELD_PHRASES: tuple[tuple[str, ...], ...] = tuple(
    tuple(p.split())
    for p in _longest_first(
        (
            "that you are holding",
            "that you re holding",
            "you are holding",
            "you re holding",
            "you are carrying",
            "you re carrying",
            "you are gripping",
            "you re gripping",
            "you have got",
            "you ve got",
            "you have",
            "you got",
            "you just grabbed",
            "you grabbed",
            "you just picked up",
            "you picked up",
            "you hold",
            "in your hand",
            "in your hands",
            "in your gripper",
            "in the gripper",
            "in your grip",
            "in hand",
            "you took",
            "you grasped",
            "you lifted",
            "you gripped",
            "you got gripped",
            "you got hold of",
            "you got grasped",
            "you got held",
        )
    )
)

#: British nouns with two American readings, read as the one the catalog uses: "the bin"
#: is the trash can in a kitchen that throws things in the trash, and stays itself in a
#: warehouse of totes. British form -> (American form, catalog words that choose it).
BRITISH_IF: dict[str, tuple[str, frozenset[str]]] = {
    "bin": ("trash can", frozenset({"trash", "garbage", "rubbish"})),
    "bins": ("trash cans", frozenset({"trash", "garbage", "rubbish"})),
}

#: Verbs of handling a rigid object that everyday English uses for one action, where WordNet
#: files them apart: "twist" and "swivel" under "turn" beside "rotate" (with "tilt" and
#: "flip", other actions), "slide" under "glide" while "push" is under "move", "stow" under
#: "pack". A word of a group may stand for another of its group in a verb's place, unless the
#: catalog contrasts the two (a catalog with "twist" and "rotate" tasks keeps them apart).
#: Only the handling verbs of a manipulator: nothing of one robot's objects or places.
HANDLING_GROUPS: tuple[frozenset[str], ...] = tuple(
    frozenset(g.split(","))
    for g in (
        "rotate,twist,spin,swivel,pivot,twirl",
        "push,slide,shove,nudge,scoot",
        "store,stow,put away,tuck away",
        "put,pop",
        "stack,pile,heap,pile up",
        "unstack,take apart,pull apart,dismantle,disassemble,undo",
    )
)
HANDLING: dict[str, frozenset[str]] = {w: g - {w} for g in HANDLING_GROUPS for w in g}

#: The heads of a device named by what it makes or does, said either way: "coffee maker" and
#: "coffee machine", "ice maker" and "ice machine" (WordNet has the first of each only).
DEVICE_HEADS: dict[str, str] = {"maker": "machine", "machine": "maker"}

#: "give the block a push", "take a look at": a light verb whose noun is the action.
LIGHT_VERBS = frozenset({"give", "make", "do", "take", "have"})

#: Words that only point at a noun ("the stacked blocks": "stacked" describes, it is no verb).
DETERMINERS = frozenset({"the", "a", "an", "this", "that", "these", "those", "my", "your", "its", "their"})

#: Particles a phrasal verb may carry ("switch the kettle on", "pick the block up").
PARTICLES = ("on", "off", "up", "out", "down", "away", "in", "over", "back", "apart")

#: Words that introduce a relative clause ("the bowl *that* sits on the box").
RELATIVES = frozenset({"that", "which", "who"})

#: Tokens that end a goal clause when the clause already named a place.
CLAUSE_JOINS = frozenset({"and", "then"})


def direction(token: str) -> str:
    """ "leftwards" -> "left", "forwards" -> "forward", anything else unchanged."""
    m = _DIRECTION_SUFFIX.match(token)
    if m is None:
        return token
    base = m.group(1)
    return "forward" if base == "for" else ("backward" if base == "back" else base)


def _replacements() -> tuple[tuple[str, str, str], ...]:
    """Every phrase rewrite of :func:`fold_phrases`, in order, as (first word, phrase, replacement)."""
    rules = [(p, "") for p in FILLER_PHRASES] + list(SHORTHANDS) + [(p, "") for p in DEGREE_PHRASES]
    return tuple((p.split()[0], f" {p} ", f" {r} " if r else " ") for p, r in rules)


_REPLACEMENTS = _replacements()
_RELATION_REPLACEMENTS = tuple((p.split()[0], f" {p} ", f" {r} ") for p, r in RELATIONS)


def fold_phrases(normalized: str) -> str:
    """Multi-word relations and direction phrases to one token ("to the right hand side" -> "to the right")."""
    text = f" {_DIRECTION_PHRASE.sub(lambda m: m.group(1), normalized)} "
    words = set(text.split())
    # a phrase can only be there if its first word is: most texts skip every rewrite
    for first, phrase, repl in _REPLACEMENTS:
        if first in words and phrase in text:
            text = text.replace(phrase, repl).replace(phrase, repl)
            words.update(repl.split())
    if "little" in words:
        text = f" {_LITTLE.sub('', text.strip())} "
    for first, phrase, repl in _RELATION_REPLACEMENTS:
        if first in words:
            text = text.replace(phrase, repl)
    return text.strip()


def _plural(word: str) -> str:
    if word.endswith("y") and word[-2:-1] not in ("a", "e", "o", "u"):
        return word[:-1] + "ies"
    if word.endswith(("s", "x", "ch", "sh")):
        return word + "es"
    return word + "s"


def _british_forms() -> dict[tuple[str, ...], tuple[str, ...]]:
    forms: dict[tuple[str, ...], tuple[str, ...]] = {}
    for gb, us in BRITISH.items():
        g, u = gb.split(), us.split()
        forms[tuple(g)] = tuple(u)
        if not g[-1].endswith("s"):  # "lorries" -> "trucks"
            forms[(*g[:-1], _plural(g[-1]))] = (*u[:-1], _plural(u[-1]))
    return forms


_BRITISH_FORMS = _british_forms()
_BRITISH_FIRST = frozenset({k[0] for k in _BRITISH_FORMS} | set(BRITISH_IF))
_BRITISH_LONGEST = max(len(k) for k in _BRITISH_FORMS)


def american(toks: list[str], catalog: frozenset[str] = frozenset()) -> list[str]:
    """British nouns (:data:`BRITISH`, singular or plural; :data:`BRITISH_IF` where the
    ``catalog``'s words choose the reading) said the American way, except in a verb's place
    (the first word of a clause: "tap the screen")."""
    if not _BRITISH_FIRST.intersection(toks):
        return toks
    out: list[str] = []
    k = 0
    while k < len(toks):
        if toks[k] not in _BRITISH_FIRST:
            out.append(toks[k])
            k += 1
            continue
        verb_place = all(t in FUNCTION_WORDS for t in toks[:k]) or toks[k - 1] in CLAUSE_JOINS
        alt = BRITISH_IF.get(toks[k])
        if alt is not None and not verb_place and alt[1] & catalog:
            out.extend(alt[0].split())
            k += 1
            continue
        for n in range(min(_BRITISH_LONGEST, len(toks) - k), 0, -1):
            us = _BRITISH_FORMS.get(tuple(toks[k : k + n]))
            if us is not None and not verb_place:
                out.extend(us)
                k += n
                break
        else:
            out.append(toks[k])
            k += 1
    return out


_HELD_FIRST = frozenset(p[0] for p in HELD_PHRASES)


def held(toks: list[str]) -> list[str]:
    """ "the block in your gripper" -> "the block holding" (see :data:`HELD_PHRASES`): after
    an object only, so "put it in your hand" keeps its place."""
    if not _HELD_FIRST.intersection(toks):
        return toks
    out: list[str] = []
    k = 0
    while k < len(toks):
        if toks[k] in _HELD_FIRST and out and out[-1] not in FUNCTION_WORDS and out[-1] not in RELATION_WORDS:
            hit = next((p for p in HELD_PHRASES if tuple(toks[k : k + len(p)]) == p), None)
            if hit is not None:
                out.append("holding")
                k += len(hit)
                continue
        out.append(toks[k])
        k += 1
    return out


#: What may follow a request's last word: "put the kettle on, *would you*", "... on *please*".
AFTER_REQUEST = frozenset({"please", "would", "could", "can", "you", "thanks", "thank", "ta", "love", "then", "now"})

#: Verbs that say a device's switch is worked, with "on"/"off": "flick the kettle on".
SWITCHING_VERBS = frozenset({"power", "flick", "flip"})


def powered(toks: list[str]) -> list[str]:
    """ "power on/up X", "power X off/down", "flick the kettle on", "put the kettle on" -> "turn
    on X", "turn X off", "turn the kettle on" (see :data:`POWER_VERBS`, :data:`SWITCHING_VERBS`);
    "flip the block over" has no "on"/"off" and stays."""
    content = [k for k, t in enumerate(toks) if t not in FUNCTION_WORDS]
    if (
        len(content) > 2
        and toks[content[0]] == "put"
        and toks[content[-1]] == "on"
        and toks[content[0] + 1] in DETERMINERS
        and set(toks[content[-1] + 1 :]) <= AFTER_REQUEST  # not "on *it*", "on top of *another*"
    ):
        # British "put the kettle on": with nothing after "on", it is switched on, not put somewhere
        return [*toks[: content[0]], "turn", *toks[content[0] + 1 :]]
    if not SWITCHING_VERBS.intersection(toks):
        return toks
    out = list(toks)
    for k, t in enumerate(toks):
        if t not in SWITCHING_VERBS:
            continue
        # "up"/"down" only after "power": "flip the block up" is no switch
        said = POWER_VERBS if t == "power" else ("on", "off")
        particle = next((j for j in range(k + 1, min(k + 5, len(toks))) if toks[j] in said), None)
        if particle is not None:
            out[k] = "turn"
            out[particle] = POWER_VERBS[toks[particle]]
    return out
