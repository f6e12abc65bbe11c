"""English constructions that say a task another way, rewritten to the plain imperative.

General English, the same for every robot's task list, applied to a text's tokens (after
:mod:`manager.router.english` folded its phrases) before the word check reads them, in the
catalog and the query alike:

* "put the milk *back* in the fridge", "inside the large *one*", "aisle *number* five",
  "fold the towels *neatly*": words that say nothing the rest does not;
* "the *highest* shelf" is "the top shelf"; "the *stove top*", "the *tabletop*" are the
  stove and the table where the catalog names them;
* "open the dishwasher *door*", "shut the door of the microwave": with a verb of opening,
  a thing's door or lid is the thing;
* the action said after its object ("the floor needs a good sweep", "the drawer needs
  closing", "could use a wipe", "get the LED switched on"), said as a noun after a light
  verb ("give the block a push", "give the counter a good wipe", "a rotation"), or as the
  place a thing is put in ("put the blocks in a stack"), or as things put on one another
  ("pile the blocks on top of one another").

Nothing here names an object or an action of one domain; the words a rule looks for are
closed-class English (articles, light verbs, "needs", "door"/"lid" with "open"/"close").
"""

from __future__ import annotations

from manager.router import english
from manager.router.wordnet import WordNet

#: Adjectives a light verb's noun may carry without changing the action ("a *good* sweep").
LIGHT_ADJECTIVES = frozenset({"good", "quick", "proper", "thorough", "little", "gentle", "careful", "nice"})


def rewrite(toks: list[str], wn: WordNet | None, surface: frozenset[str], catalog_verbs: frozenset[str]) -> list[str]:
    """Every rewrite of the module docstring, in order. ``surface``: the catalog's words;
    ``catalog_verbs``: the first word of each catalog instruction."""
    toks = _fillers(toks, wn)
    toks = [
        english.POSITIONS[t] if t in english.POSITIONS and k and toks[k - 1] in (*english.DETERMINERS, "s") else t
        for k, t in enumerate(toks)
    ]
    toks = drop_closures(toks, surface)
    toks = surfaces(toks, surface)
    if wn is not None:
        toks = object_first(toks, wn)
    toks = arranged(toks, catalog_verbs)
    toks = reciprocal(toks, catalog_verbs)
    if wn is not None:
        toks = state_first(toks, wn)
    # "aisle *number* five": the marker says nothing the number does not.
    toks = [
        t
        for k, t in enumerate(toks)
        if not (t in english.NUMBER_MARKERS and k + 1 < len(toks) and is_number(toks[k + 1]))
    ]
    if wn is not None:
        # "fold the towels *neatly*": a manner adverb (a word WordNet knows only as an
        # adverb, in -ly) says how, not which task.
        toks = [t for t in toks if not (t.endswith("ly") and {pos for _, pos in wn.lemmas(t)} == {"r"})]
    return light_verb(toks, wn)


def _fillers(toks: list[str], wn: WordNet | None) -> list[str]:
    # "put the milk *back* in the fridge": before a preposition "back" says the object
    # returns to a place, which the place itself already names (not "the back of").
    toks = [
        t
        for k, t in enumerate(toks)
        if not (
            t == "back"
            and 0 < k < len(toks) - 1
            and (relation_next(toks, k) or (toks[k + 1] in ("down", "up") and relation_next(toks, k + 1)))
        )
    ]
    if wn is None:
        return toks
    # "inside the large *one*": after an article and an adjective, "one" stands for a noun
    # said before; no number ("from rack one" keeps it: no article before "rack").
    return [
        t
        for k, t in enumerate(toks)
        if not (
            t == "one"
            and k > 1
            and toks[k - 2] in english.DETERMINERS
            and any(pos == "a" for _, pos in wn.lemmas(toks[k - 1]))
            and (
                k + 1 == len(toks)
                or toks[k + 1] in english.FUNCTION_WORDS
                or relation_next(toks, k)
                or english.direction(toks[k + 1]) in ("left", "right")  # "the blue one rightwards"
            )
        )
    ]


def light_verb(toks: list[str], wn: WordNet | None) -> list[str]:
    """ "(could you) give the block a push": the noun after the article is the action, the verb is light."""
    first = next((k for k, t in enumerate(toks) if t not in english.FUNCTION_WORDS), None)
    if not (
        first is not None
        and len(toks) > first + 2
        and toks[first] in english.LIGHT_VERBS
        and (
            any(t in ("a", "an", "some") for t in toks[first + 2 :])
            # "make a stack of the blocks" (not "take a block from the drawer")
            or (toks[first + 1] in ("a", "an") and toks[first] in ("make", "give", "do"))
        )
    ):
        return toks
    toks = toks[:first] + toks[first + 1 :]
    # "give the counter a *good* wipe": the action's adjective says how
    k = next(i for i in range(first, len(toks)) if toks[i] in ("a", "an", "some"))
    while k + 2 < len(toks) and toks[k + 1] in LIGHT_ADJECTIVES:
        del toks[k + 1]
    # "give the block a rotation": the action's noun, said as its verb
    if k + 1 < len(toks) and wn is not None and not wn.is_verb(toks[k + 1]):
        verb = deverbal(toks[k + 1])
        if verb is not None and wn.is_verb(verb):
            toks = [*toks[: k + 1], verb, *toks[k + 2 :]]
    return toks


def object_first(toks: list[str], wn: WordNet) -> list[str]:
    """The object first, the action after: "the kitchen floor needs a good sweep", "the drawer
    needs closing", "get the LED switched on" are "sweep the kitchen floor", "close the
    drawer", "switch the LED on"."""
    first = next((k for k, t in enumerate(toks) if t not in english.FUNCTION_WORDS), None)
    if first is None:
        return toks
    if (
        toks[first] in ("get", "gets", "have", "has")
        and first + 1 < len(toks)
        and toks[first + 1] in english.DETERMINERS
    ):
        # "get the LED switched on": the participle is the action
        for p in range(first + 2, len(toks)):
            if toks[p].endswith("ed") and verb_base(toks[p], wn) is not None:
                return [*toks[:first], toks[p], *toks[first + 1 : p], *toks[p + 1 :]]
        return toks
    need = next(
        (
            i
            for i, t in enumerate(toks)
            if i > first and (t in ("needs", "need") or (t == "use" and toks[i - 1] in ("could", "can")))
        ),
        None,
    )
    if need is None:
        return toks
    j = need + 1
    while j < len(toks) and (toks[j] in ("a", "an", "to", "be", "some") or toks[j] in LIGHT_ADJECTIVES):
        j += 1
    if j >= len(toks) or toks[j] in english.FUNCTION_WORDS or verb_base(toks[j], wn) is None:
        return toks
    return [*toks[:first], toks[j], *toks[first:need], *toks[j + 1 :]]


def arranged(toks: list[str], catalog_verbs: frozenset[str]) -> list[str]:
    """ "put the blocks in a stack" is "stack the blocks": a verb of putting whose place is
    "a" + one of the catalog's verbs as a noun says that action ("put the apple in a bowl"
    stays a placement)."""
    first = next((k for k, t in enumerate(toks) if t not in english.FUNCTION_WORDS), None)
    if first is None or toks[first] not in STACKING_VERBS:
        return toks
    for k in range(first + 2, len(toks) - 2):
        if toks[k] in ("in", "into") and toks[k + 1] in ("a", "an", "one") and toks[k + 2] in catalog_verbs:
            return [*toks[:first], toks[k + 2], *toks[first + 1 : k], *toks[k + 3 :]]
    return toks


#: Verbs that say what state a thing is in: "the frying pan *is* dirty", "the plants *look* dry".
COPULAS = frozenset({"is", "are", "s", "looks", "look", "seems", "seem", "got", "gets"})
#: Words of degree and time in a state: "it's *still* on", "*really* dirty", "*no longer*".
STATE_ADVERBS = frozenset({"still", "really", "very", "so", "quite", "pretty", "a", "bit", "no", "longer", "all"})


def state_first(toks: list[str], wn: WordNet) -> list[str]:
    """ "the frying pan is dirty, wash it", "the drawer is open, please close it": a thing's state
    said before the request that refers to it ("it", "them") names the thing; the state itself
    is no part of the task (the request says what to do about it). Read as the request with the
    thing in the pronoun's place: "wash the frying pan"."""
    first = next((k for k, t in enumerate(toks) if t not in english.FUNCTION_WORDS), None)
    if first is None or toks[first] in english.RELATION_WORDS:
        return toks
    cop = next((k for k in range(first + 1, len(toks)) if toks[k] in COPULAS), None)
    join = next((k for k in range(first + 1, len(toks)) if toks[k] in ("then", "so")), None)
    if cop is None or join is None or not cop < join or not {"it", "them"} & set(toks[join:]):
        return toks
    state = toks[cop + 1 : join]
    if not state or not all(
        t in STATE_ADVERBS or t in ("on", "off") or any(pos in ("a", "r") for _, pos in wn.lemmas(t)) for t in state
    ):
        return toks
    # the thing said where the request refers to it: "wash the frying pan for me"
    thing = [t for t in toks[:cop] if t not in english.FUNCTION_WORDS or t in english.DETERMINERS]
    rest = toks[join + 1 :]
    k = next(i for i, t in enumerate(rest) if t in ("it", "them"))
    return [*rest[:k], *thing, *rest[k + 1 :]]


#: "on top of *one another*": the things put are put on each other.
RECIPROCALS = (("one", "another"), ("each", "other"), ("the", "other"), ("another",), ("one", "on", "another"))


#: What stacked things make: "stack the blocks *into a tower*" says what "stack" does.
STACKS = frozenset({"tower", "stack", "pile", "heap"})


def reciprocal(toks: list[str], catalog_verbs: frozenset[str]) -> list[str]:
    """ "pile the blocks on top of one another", "put one block on top of the other" is "stack
    the blocks" where the catalog stacks things: things put on each other are stacked; "stack
    the blocks into a tower" says no more than "stack the blocks"."""
    first = next((k for k, t in enumerate(toks) if t not in english.FUNCTION_WORDS), None)
    if "stack" not in catalog_verbs or first is None or toks[first] not in STACKING_VERBS:
        return toks
    for k in range(first + 2, len(toks) - 2):
        if toks[k] in ("into", "in") and toks[k + 1] in ("a", "one") and toks[k + 2] in STACKS and k + 3 == len(toks):
            return [*toks[:first], "stack", *toks[first + 1 : k]]
    for k in range(first + 2, len(toks)):
        if toks[k] in ("on", "onto", "upon", "atop") and tuple(toks[k + 1 :]) in RECIPROCALS:
            things = [t for t in toks[first + 1 : k] if t != "one"]
            return [*toks[:first], "stack", *things]
    return toks


#: Verbs that put things somewhere (see :func:`reciprocal`).
STACKING_VERBS = frozenset({"put", "place", "set", "lay", "pile", "stack", "arrange", "load"})


def surfaces(toks: list[str], surface: frozenset[str]) -> list[str]:
    """ "on the stove top", "off the tabletop", "the table surface": a thing's top surface, as a
    place, is the thing the catalog names ("tabletop" where the catalog says "table")."""
    out: list[str] = []
    for k, t in enumerate(toks):
        if t.endswith("top") and len(t) > 5 and t[:-3] in surface and t not in surface:
            t = t[:-3]
        elif t == "surface" and out and out[-1] in surface and t not in surface:
            continue  # "from the table surface": the table's surface is the table
        elif (
            t == "top"
            and out
            and out[-1] not in english.FUNCTION_WORDS
            and out[-1] not in english.RELATION_WORDS
            and any(x in english.RELATION_WORDS for x in toks[max(0, k - 3) : k])
        ):
            continue
        out.append(t)
    return out


def drop_closures(toks: list[str], catalog: frozenset[str] = frozenset()) -> list[str]:
    """ "open the dishwasher door", "shut the door of the microwave": with a verb of opening,
    the door or lid of a thing named beside it is that thing ("open the sliding door" and
    "wipe the oven door" keep theirs); "put the mug in the microwave and shut the door" in a
    catalog that names no door is the microwave's."""
    if not any(t in english.OPENING_VERBS for t in toks):
        return toks
    out: list[str] = []
    k = 0
    while k < len(toks):
        t = toks[k]
        if t in english.CLOSURES and catalog and not (english.CLOSURES & catalog) and out and out[-1] == "the":
            out[-1] = "it"  # "shut the door": the thing just named
            k += 1
            continue
        if t in english.CLOSURES:
            if len(out) > 1 and out[-1] == "s":  # "the oven's door": the possessive goes too
                out.pop()
            before = out[-1] if out else ""
            if before and before not in english.FUNCTION_WORDS and before not in english.OPENING_VERBS:
                k += 1  # "the dishwasher door"
                continue
            j = k + 1
            if j < len(toks) and toks[j] in ("of", "on"):  # "the door of the microwave", "the door on the oven"
                j += 1
                while j < len(toks) and toks[j] in english.DETERMINERS:
                    j += 1
                if j < len(toks) and toks[j] not in english.FUNCTION_WORDS:
                    k = j  # "the door of the microwave": keep "the", then the thing
                    continue
        out.append(t)
        k += 1
    return out


def deverbal(noun: str) -> str | None:
    """ "rotation" -> "rotate", "inspection" -> "inspect": the verb an action noun is made from."""
    if noun.endswith("ation"):
        return noun[: -len("ation")] + "ate"
    if noun.endswith("ion"):
        return noun[: -len("ion")]
    return None


def verb_base(tok: str, wn: WordNet) -> str | None:
    """The verb ``tok`` is a form of ("sweep", "closing", "swept"), or None."""
    return next((lemma for lemma, pos in wn.lemmas(tok) if pos == "v"), None)


_NUMBER_UNITS = frozenset(english.NUMBER_WORDS.values())


def is_number(tok: str) -> bool:
    return tok.isdigit() or tok in english.NUMBER_WORDS or tok in _NUMBER_UNITS


def relation_next(toks: list[str], k: int) -> bool:
    """Whether a preposition follows token ``k`` ("back *in* the fridge", "the large one *in* ...")."""
    return k + 1 < len(toks) and (toks[k + 1] in english.RELATION_WORDS or toks[k + 1] == "to")
