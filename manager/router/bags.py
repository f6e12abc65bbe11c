"""Word-bag and word-sequence steps of the alignment that need no catalog state.

:class:`~manager.router.alignment.AlignmentAnalyzer` keeps what depends on the catalog
(vocabulary, rarity, WordNet readings); these only look at the words they are given:
which contrasts a catalog's bags imply, how strong a match's evidence is, a bag in the
candidate's words, a compound glued from two candidate words, a placement said with "goes",
and objects swapped across the relation.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

from manager.router import english
from manager.router.units import RELATIONS

JOIN = "\t"  # one query word standing for several candidate words ("lightbulb": "light", "bulb")

_RANKS = (
    "same word",
    "inflection",
    "compound",
    "spelling",
    "WordNet synonym",
    "WordNet hypernym",
    "WordNet hyponym",
    "WordNet hyponym (the same compound said more fully)",
    "a handling verb of the same action",
    "a device's other head",
    "derived adjective",
)


def rank(how: str) -> int:
    """How strong a match's evidence is (lower is stronger); phrasal forms come last."""
    return _RANKS.index(how) if how in _RANKS else len(_RANKS)


def rewrite(bag: Counter[str], mapping: dict[str, str]) -> Counter[str]:
    out: Counter[str] = Counter()
    for w, n in bag.items():
        for v in mapping.get(w, w).split(JOIN):
            out[v] += n
    return out


def contrasts(bags: Sequence[Counter[str]]) -> dict[str, frozenset[str]]:
    """Word pairs the catalog tells apart: two instructions whose words differ in exactly one.

    One pass per (instruction, word): instructions that agree once one word is left out
    differ in that slot, so hashing "the bag minus one word" finds every such pair in
    O(words) instead of comparing all pairs of instructions.
    """
    slots: dict[tuple[tuple[str, int], ...], set[str]] = {}
    for bag in bags:
        for w in bag:
            rest = bag.copy()
            rest[w] -= 1
            key = tuple(sorted((k, n) for k, n in rest.items() if n > 0))
            slots.setdefault(key, set()).add(w)
    out: dict[str, set[str]] = {}
    for words in slots.values():
        if len(words) > 1:
            for w in words:
                out.setdefault(w, set()).update(words - {w})
    return {w: frozenset(s) for w, s in out.items()}


def glued(u: str, c_left: Counter[str]) -> list[str]:
    """Two candidate words ``u`` is written as, one after the other ("lightbulb"), or []."""
    for a in c_left:
        if c_left[a] > 0 and u.startswith(a) and u != a:
            rest = u[len(a) :]
            if c_left.get(rest, 0) > 0:
                return [a, rest]
    return []


#: Between an object and "go": "the cream cheese *should* go into the bowl", "the tote
#: *needs to* go back on the shelf".
_BEFORE_GO = frozenset({"should", "must", "can", "could", "will", "would", "needs", "need", "has", "have", "to"})


def placement(raw: list[str]) -> bool:
    """ "the milk goes in the fridge", "white mug goes on the left plate": an object, then
    "go(es)" and a relation, says where the object is to be put, without a verb of its own."""
    for k, t in enumerate(raw):
        if t not in ("go", "goes", "belong", "belongs") or not 0 < k < len(raw) - 1:
            continue
        if not (raw[k + 1] in english.RELATION_WORDS or raw[k + 1] == "to"):
            continue
        j = k - 1
        while j > 0 and raw[j] in _BEFORE_GO:
            j -= 1
        if raw[j] not in english.FUNCTION_WORDS:
            return True
    return False


def swapped(query: list[str], cand: list[str]) -> bool:
    """The same words on the other side of the relation: "put the large box in the small
    box" for "put the small box in the large box"."""

    def sides(seq: list[str]) -> tuple[Counter[str], Counter[str]] | None:
        k = next((i for i, w in enumerate(seq) if w in RELATIONS), None)
        return None if k is None or k == 0 else (Counter(seq[:k]), Counter(seq[k + 1 :]))

    q, c = sides(query), sides(cand)
    if q is None or c is None:
        return False
    (qh, qt), (ch, ct) = q, c
    return bool((qh & (ct - ch)) and (qt & (ch - ct)))
