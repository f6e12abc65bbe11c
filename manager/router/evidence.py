"""Word-pair evidence: how one query word can be one candidate word, given the catalog.

:class:`WordEvidence` sits between :class:`~manager.router.units.WordUnits` (the word units)
and :class:`~manager.router.alignment.AlignmentAnalyzer` (the whole query/candidate
alignment, which sets the catalog's statistics these methods read). A pair is the same word,
a compound, an inflection, a misspelling, a WordNet synonym, hypernym or hyponym, a handling
verb of the same action or a device's other head ("coffee maker" for "coffee machine"), unless
the catalog contrasts the two words or the relation holds only in a sense that does not fit
where the candidate uses the word (see :mod:`manager.router.alignment`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection, Iterable

from manager.router import english
from manager.router.analyzer import _osa_distance
from manager.router.units import NUMBERS, PLACE, RELATIONS, WordUnits
from manager.router.wordnet import WordNet


class WordEvidence(WordUnits):
    """The word-pair checks of the alignment; the catalog statistics they read are set by
    :meth:`~manager.router.alignment.AlignmentAnalyzer.set_catalog`."""

    senses: int
    contrasts: dict[str, frozenset[str]]
    _postings: dict[str, list[int]]
    _bags: list[Counter[str]]

    def _same(
        self,
        u: str,
        v: str,
        cbag: Counter[str] | None = None,
        verbs: Collection[str] | None = None,
        *,
        other_sense: bool = False,
    ) -> str | None:
        """How query unit ``u`` can be candidate unit ``v`` (``verbs``: the candidate's verb slots;
        ``other_sense``: the query uses the catalog word ``u`` as another verb, see
        :meth:`other_sense`), or None."""
        if u == v:
            return "same word"
        if u.replace(" ", "") == v.replace(" ", ""):
            return "compound"
        if u in RELATIONS or v in RELATIONS or v in self.contrasts.get(u, ()):  # the catalog tells them apart
            return None
        if english.DEVICE_HEADS.get(u) == v:  # "the coffee maker" for "the coffee machine"
            return "a device's other head"
        wn = self.wordnet
        catalog_word = u in self.vocab and not other_sense
        if wn is not None:
            lu = {lemma for lemma, _ in wn.lemmas(u)}
            if lu and lu & {lemma for lemma, _ in wn.lemmas(v)}:
                return "inflection"
        if not catalog_word and min(len(u), len(v)) >= 4 and " " not in u + v and _osa_distance(u, v, 1) <= 1:
            return "spelling"
        if wn is not None and _material(wn, u, v):
            return "derived adjective"
        how = None if wn is None else self._same_wordnet(wn, u, v, cbag, verbs, catalog_word)
        if how is None and self._handling(u, v, cbag, verbs, catalog_word):
            return "a handling verb of the same action"
        return how

    def _same_wordnet(
        self,
        wn: WordNet,
        u: str,
        v: str,
        cbag: Counter[str] | None,
        verbs: Collection[str] | None,
        catalog_word: bool,
    ) -> str | None:
        """:meth:`_same` once spelling and inflection have said nothing: a WordNet relation."""
        rel, pos = wn.relation_pos(u, v, senses=self.senses)
        # A verb sense where the candidate has no verb is a pun ("box" and "package" are
        # the same only as verbs): an imperative's verbs stand where :meth:`verb_slots` finds them.
        if verbs is not None and v not in verbs:
            pos = "n" if pos == "v" else pos
            verb_only = wn.relation_pos(u, v, senses=self.senses)[1] == "v" and not self._noun_synonyms(u, v)
            if rel == "synonym" and verb_only:
                return None
        if rel == "synonym":
            return "WordNet synonym"
        if rel not in ("hyponym", "hypernym"):
            return None
        return self._same_kind(wn, u, v, rel, pos, cbag, verbs, catalog_word)

    def _same_kind(
        self,
        wn: WordNet,
        u: str,
        v: str,
        rel: str,
        pos: str,
        cbag: Counter[str] | None,
        verbs: Collection[str] | None,
        catalog_word: bool,
    ) -> str | None:
        """:meth:`_same` for a hyponym or hypernym ``rel``: when a kind of a thing may stand for it."""
        if verbs is not None and v in verbs and wn.is_verb(u) and wn.is_verb(v):
            pos = "v"
        if catalog_word and not (pos == "v" and cbag is not None and self._apart(u, cbag)):
            return None
        # A verb's hyponym is a manner of doing it ("nudge" is a way to push; in a verb's
        # place two verbs are read as verbs even where WordNet relates only their nouns); a
        # noun's is another thing ("chocolate milk" is not the catalog's milk, "crates" are not
        # "boxes"), its hypernym the same thing named loosely ("refrigerator" for "fridge") when
        # that holds in the words' first senses ("hook" is a hypernym of a rare sense of
        # "rack") and fits no rival.
        if pos != "v" and rel == "hyponym" and _said_more_fully(u, v):
            return "WordNet hyponym (the same compound said more fully)"
        if pos != "v" and (rel == "hyponym" or wn.relation(u, v, senses=max(self.senses, 0) or 2) != "hypernym"):
            return None
        rivals = [
            w for w in self.contrasts.get(v, ()) if wn.relation(u, w, senses=self.senses) not in (None, "antonym")
        ]
        return None if rivals else f"WordNet {rel}"

    def _handling(
        self, u: str, v: str, cbag: Counter[str] | None, verbs: Collection[str] | None, catalog_word: bool
    ) -> bool:
        """ "twist" for the candidate's "rotate" (:data:`~manager.router.english.HANDLING_GROUPS`):
        in the candidate's verb slot only, and a catalog verb only where the catalog uses it in
        tasks apart from the candidate's ("push" of the blocks for "slide" of the door)."""
        if v not in english.HANDLING.get(u, ()) or verbs is None or v not in verbs:
            return False
        # what the two verbs act on, not where: "push the red block to the left" and "slide
        # the door to the left" share a direction, not an object
        return not catalog_word or (cbag is not None and self._apart(u, cbag, ignore={*PLACE, *verbs}))

    def _noun_synonyms(self, u: str, v: str) -> bool:
        wn = self.wordnet
        if wn is None:
            return False
        su = {x for x in wn.synsets(u, self.senses) if wn.pos_of(x) != "v"}
        return bool(su & wn.synsets(v, self.senses))

    def other_sense(self, u: str, qbag: Counter[str]) -> bool:
        """Whether the catalog says verb ``u`` only with a source ("take the boxes *off* the
        pallet": to take off) and the query says it with none ("take the pallet to the loading
        dock": to carry): then the query's ``u`` is not the catalog's."""
        uses = self._postings.get(u, ())
        return bool(uses) and qbag["off"] == 0 and all(self._bags[i]["off"] > 0 for i in uses)

    def _apart(self, u: str, cbag: Counter[str], ignore: Collection[str] = ()) -> bool:
        """Whether the catalog uses ``u`` only in tasks that share no object, place or
        attribute with the candidate (words in ``ignore`` aside): then "turn" (as in "turn on
        the light bulb") may be the candidate's "rotate", while "wipe" ("wipe the kitchen
        counter") may not be the "sweep" of "sweep the kitchen floor"."""
        words = {w for w in cbag if w not in RELATIONS and w not in NUMBERS and w not in ignore}
        return all(not (words & set(self._bags[i])) for i in self._postings.get(u, ()))

    def _same_phrasal(self, u: str, v: str, qp: Iterable[str], cp: Iterable[str], *, verb: bool = False) -> str | None:
        """ "switch ... on" for "turn on", "pick ... up" for "lift": the verbs with their particles;
        a query ``verb`` also as its synonyms' ("place ... in": "put in", a synonym of "store")."""
        wn = self.wordnet
        if wn is None or u in RELATIONS or v in RELATIONS:
            return None
        qp = tuple(qp)
        qforms = [u] + [f"{u} {p}" for p in qp if " " not in u]
        cforms = [v] + [f"{v} {p}" for p in cp if " " not in v]
        if verb and " " not in u and qp and " " not in v:
            for x in wn.verb_synonyms(u):
                for p in qp:
                    if " " not in x and wn.relation(f"{x} {p}", v, senses=self.senses) == "synonym":
                        return f"WordNet synonym ({u!r} as {x!r}: {x + ' ' + p!r}/{v!r})"
        for a in qforms:
            for b in cforms:
                if (a, b) == (u, v):
                    continue
                if " " in a and b in english.HANDLING.get(a, ()):  # "take ... apart" for "unstack"
                    return f"a handling verb of the same action ({a!r}/{b!r})"
                if not (wn.knows(a) and wn.knows(b)):
                    continue
                rel, pos = wn.relation_pos(a, b, senses=self.senses)
                if rel == "synonym" or (rel in ("hyponym", "hypernym") and pos == "v" and u not in self.vocab):
                    return f"WordNet {rel} ({a!r}/{b!r})"
        return None


def _said_more_fully(u: str, v: str) -> bool:
    """ "dining-room table" for "dining table": a compound whose words hold the candidate
    compound's, first and last alike ("chocolate milk" is not "milk": the candidate is no compound)."""
    uw, vw = u.replace("-", " ").split(), v.split()
    return len(vw) > 1 and uw[0] == vw[0] and uw[-1] == vw[-1] and set(vw) <= set(uw)


def _material(wn: WordNet, u: str, v: str) -> bool:
    """ "the wood cabinet" is "the wooden cabinet": a noun and its "-en" adjective of material
    ("wool"/"woollen", "gold"/"golden"), both known to WordNet."""
    noun, adj = (u, v) if len(u) < len(v) else (v, u)
    if adj not in (noun + "en", noun + "len", noun + "n"):
        return False
    return any(pos == "n" for _, pos in wn.lemmas(noun)) and any(pos == "a" for _, pos in wn.lemmas(adj))
