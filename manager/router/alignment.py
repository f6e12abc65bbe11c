"""The default word check: align the query's content words with a candidate's, for any task list.

No word list is written per domain. What the check knows:

* **Closed-class English** (:mod:`manager.router.english`): function words are dropped,
  prepositions folded to the relation they name ("into" is "in", "out of" is "off"),
  number words and digits made one, "leftwards" read as "left".
* **The catalog itself**: its vocabulary (a query word the catalog uses names *that*
  catalog thing), rarity weights, and its *contrasts*: two catalog instructions that
  differ in one word (red/blue in "push the red block ...", on/off in "turn on/off the
  LED") say those words are different tasks, whatever a dictionary says of them.
* **WordNet** (:mod:`manager.router.wordnet`): whether two words name the same thing
  (a shared synset, or one directly a kind of the other: cube/block, lightbulb/light bulb,
  raise/lift, fridge/refrigerator), or are antonyms (open/close).
* **Spelling**: an unknown word one edit from exactly one catalog word is that word (or
  from another WordNet name of one: "refridgerator" for the catalog's "fridge").
* **Handling verbs** (:data:`manager.router.english.HANDLING_GROUPS`): the verbs of one action
  on a rigid object that WordNet files apart ("twist" for "rotate", "slide" for "push"), in a
  verb's place only, unless the catalog uses the word on the same things.

Each content word of the query is matched with one of the candidate's: the same word
(after inflection), the same word misspelt, a compound written in one or two words, or a
WordNet synonym/hypernym/hyponym. A query word that matches nothing is a contradiction:
the query names an object, attribute, place or action the candidate lacks ("the *large*
red block", "the red *ball*", "the *green* block"), also when the catalog never uses that
word. A query word the catalog uses elsewhere may only match a candidate word through a
WordNet synonym that the catalog does not contrast with it. A hypernym that fits two
contrasting catalog words ("the light" for "the light bulb" and "the LED") matches
neither. The candidate's own words must be named (``min_coverage``, weighted by rarity).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Collection, Sequence

from manager.router import english
from manager.router.analyzer import Alignment, QueryView
from manager.router.bags import JOIN, glued, placement, rank, rewrite, swapped
from manager.router.bags import contrasts as _contrasts
from manager.router.evidence import WordEvidence
from manager.router.units import NUMBERS, RELATIONS
from manager.router.wordnet import WordNet, get_wordnet

#: Evidence that a query word is a kind of the candidate's word, or the reverse.
_KINDS = frozenset({"WordNet hyponym", "WordNet hypernym"})


class AlignmentAnalyzer(WordEvidence):
    """The catalog's statistics and the query/candidate alignment (see the module docstring);
    the word units come from :class:`~manager.router.units.WordUnits`, the word-pair evidence
    from :class:`~manager.router.evidence.WordEvidence`.

    ``senses`` > 0 limits WordNet to each word's first senses; ``unseen_verbs`` lets an
    unseen verb stand for the candidate's verb where the catalog never contrasts that verb
    and nothing else differs (see :meth:`align`).
    """

    #: Relation and number units weigh this much of their rarity in coverage: "wrap the
    #: pallet with plastic film" for "... in plastic film" says everything that matters.
    LIGHT = 0.3
    #: An unseen verb that, in its most frequent sense, changes or makes its object ("dry",
    #: "heat", "paint", "cook") is its own task, not a way of saying the candidate's: it never
    #: stands in for a catalog verb (moving, taking and putting verbs may: "grab", "pop", "wheel").
    CHANGE_CLASSES = frozenset({"change", "creation"})
    #: A catalog verb in front of this many tasks is a general one (see :meth:`_general`).
    GENERAL_VERB_TASKS = 3

    def __init__(
        self,
        *,
        wordnet: Callable[[], WordNet] | None = get_wordnet,
        senses: int = 0,
        unseen_verbs: bool = True,
        verb_cosine: float = 0.85,
    ) -> None:
        super().__init__(wordnet=wordnet)
        self.senses = senses
        self.unseen_verbs = unseen_verbs
        self.verb_cosine = verb_cosine
        self.idf: dict[str, float] = {}
        self.contrasts: dict[str, frozenset[str]] = {}
        self._particles: list[frozenset[str]] = []
        self._sequences: list[list[str]] = []
        self._postings: dict[str, list[int]] = {}
        self._bags: list[Counter[str]] = []
        self._clause_keys: list[list[Counter[str]]] = []
        self._verbs: list[list[str]] = []
        self._raws: list[list[str]] = []

    # ------------------------------------------------------------------ catalog
    def set_surface(self, normalized: Sequence[str]) -> None:
        """The catalog's raw words, before its bags are read (see :meth:`set_catalog`)."""
        self.surface = frozenset(t for n in normalized for t in n.split())
        self.catalog_verbs = frozenset(n.split()[0] for n in normalized if n.split())
        self._unit_cache.clear()
        self._raw_cache.clear()

    def set_catalog(self, normalized: Sequence[str], bags: Sequence[Counter[str]]) -> None:
        vocab: set[str] = set()
        df: Counter[str] = Counter()
        for b in bags:
            vocab.update(b)
            df.update(set(b))
        self.vocab = frozenset(vocab)
        surface = frozenset(t for n in normalized for t in n.split())
        if surface != self.surface:
            self.set_surface(normalized)
        self._unspaced = {w.replace(" ", ""): w for w in vocab}
        self._postings = {}
        for i, b in enumerate(bags):
            for w in b:
                self._postings.setdefault(w, []).append(i)
        self._bags = list(bags)
        n = max(1, len(bags))
        self.idf = {w: math.log((n + 1) / (c + 0.5)) for w, c in df.items()}
        self.contrasts = _contrasts(bags)
        self._particles = [self.particles(x) for x in normalized]
        self._sequences = [self.tokens(x) for x in normalized]
        self._clause_keys = [self._keys(x) for x in normalized]
        self._raws = [self._raw(x) for x in normalized]
        self._verbs = [self.verb_slots(r) for r in self._raws]
        self._typo_cache.clear()

    def _keys(self, normalized: str) -> list[Counter[str]]:
        """Per goal clause, the words that say which goal it is: not its verb (a query's "put"
        says nothing of *which* "place it on the plate") and not its relations, unless the
        clause has nothing else ("and close it")."""
        out: list[Counter[str]] = []
        parts: list[list[str]] = [[]]
        for tok in self._raw(normalized):
            if self.ends_clause(tok, parts[-1]):
                parts.append([])
                continue
            parts[-1].append(tok)
        for p in parts:
            units = self._units(p)
            keys = [u for u in units[1:] if u not in RELATIONS]
            if units:
                out.append(Counter(keys or units))
        return out

    def unsupported_clauses(self, index: int, qbag: Counter[str], cbag: Counter[str]) -> list[Counter[str]]:
        """Candidate goal clauses the query names no key word of (beyond what other clauses
        explain): "put the black bowl on top of the wooden cabinet" names the source clause
        of "pick up the black bowl on the wooden cabinet and place it on the plate", not its goal."""
        clauses = self._clause_keys[index] if index < len(self._clause_keys) else []
        if len(clauses) < 2:
            return []
        return [cc for cc in clauses if not any(qbag[w] > cbag[w] - k for w, k in cc.items())]

    def weight(self, w: str) -> float:
        base = self.idf.get(w, 1.0)
        return base * self.LIGHT if w in RELATIONS or w in NUMBERS else base

    # ------------------------------------------------------------------ alignment
    def align(self, view: QueryView, cbag: Counter[str], index: int, score: float = 1.0) -> Alignment:
        """The query in candidate ``index``'s words (see the module docstring)."""
        q_left = view.bag - cbag
        c_left = cbag - view.bag
        mapping: dict[str, str] = {}
        matched: list[tuple[str, str, str]] = []
        cparts = self._particles[index] if index < len(self._particles) else frozenset()
        seq = self._sequences[index] if index < len(self._sequences) else []
        verbs = self._verbs[index] if index < len(self._verbs) else seq[:1]
        left_q = self._pair_up(view, q_left, c_left, cbag, verbs, cparts, mapping, matched)
        conflicts = self._unmatched(left_q, view, cbag, c_left, verbs, mapping, matched)
        c_rest = {w for w, n in c_left.items() if n > 0}
        conflicts = self._counted(conflicts, view, index, matched)
        if "off" in c_rest and not view.sources and view.bag["off"] == 0 and "to" in view.raw:
            # "take the milk *to* the fridge" says where it goes, "take the milk out of the fridge"
            # where it comes from
            conflicts.append("to")
        located = self._located_source(conflicts, c_rest, view, index, matched)
        if located is not None:
            conflicts = [c for c in conflicts if c != located]
        conflicts = self._forgive(conflicts, c_rest, view, seq, verbs, mapping, matched, score)
        unsaid = self._unsaid(view, cbag, c_rest, mapping)
        bag = rewrite(view.bag, mapping)
        if located is not None:
            bag[located] -= 1
            bag["off"] += 1
        said_as = (
            "a placement said as where the object goes"
            if placement(view.raw)  # "the milk goes in the fridge": the candidate's verbs are said
            else "a placement said without a verb"
            if self._verbless(view, cbag, verbs, mapping)
            else None
        )
        if said_as is None and self._instrument_verb(view, index, cbag) is not None:
            said_as = "the instrument said as the verb"
        if said_as is not None:
            for v in dict.fromkeys(verbs):
                if bag[v] < cbag[v]:
                    bag[v] = cbag[v]
                    matched.append(("", v, said_as))
        # "take the bowl *off* the ramekin and put it ..." says the bowl is *on* the ramekin: a
        # source dropped from a clause another follows stands for the candidate's location there.
        if view.sources:
            for v in ("on", "in"):
                if bag[v] < cbag[v] and self._first_clause_has(index, v):
                    bag[v] += 1
                    matched.append(("off", v, "a source said as where the object is"))
                    break
        clauses = [rewrite(c, mapping) for c in view.clauses]
        if not conflicts and swapped([mapping.get(w, w).split(JOIN)[0] for w in view.sequence], seq):
            return Alignment(bag, clauses, [], matched, swapped=True)
        return Alignment(bag, clauses, sorted(set(conflicts)), matched, unsaid=unsaid)

    @staticmethod
    def _after_article(u: str, view: QueryView) -> bool:
        # a gerund after "the" ("the shipping area"); not "a" ("give the block *a turn*" names the action)
        k = view.raw.index(u) if u in view.raw else -1
        return (
            u.endswith("ing")
            and k > 0
            and view.raw[k - 1] in english.DETERMINERS
            and view.raw[k - 1] not in ("a", "an")
        )

    def _located_source(
        self, conflicts: list[str], c_rest: set[str], view: QueryView, index: int, matched: list[tuple[str, str, str]]
    ) -> str | None:
        """ "take the bowl *in* the middle of the table and put it ..." for "pick up the bowl
        *from* table center and place it ...": where the object is, in the first of two clauses,
        said as where the candidate takes it from."""
        if "off" not in c_rest or len(view.clauses) < 2 or not self._first_clause_has(index, "off"):
            return None
        for v in ("in", "on"):
            if v in conflicts and view.clauses[0][v] > 0:
                matched.append((v, "off", "where the object is, said as where it is taken from"))
                return v
        return None

    def _first_clause_has(self, index: int, relation: str) -> bool:
        """Whether candidate ``index``'s first goal clause names ``relation`` (where its object is)."""
        raw = self._raws[index] if index < len(self._raws) else []
        parts = self._parts(raw)
        return len(parts) > 1 and any(self._unit(t) == relation for t in parts[0])

    @staticmethod
    def _verbless(view: QueryView, cbag: Counter[str], verbs: list[str], mapping: dict[str, str]) -> bool:
        """ "milk in the fridge please", "red tote from rack one onto the conveyor": an object
        and where it goes, with no verb at all: every word in a verb's place is one of the
        candidate's objects, and the query names a relation the candidate has."""
        if not view.verbs or not verbs:
            return False
        said = [mapping.get(w, w).split(JOIN)[0] for w in view.verbs]
        if not all(w in cbag and w not in verbs for w in said):
            return False
        if not any(w in RELATIONS for w in cbag):
            # "pallet to the loading dock please" for "move the pallet to the loading dock"
            return "to" in view.raw[1:]
        return any(w in RELATIONS and cbag[w] > 0 for w in view.bag)

    def _pair_up(
        self,
        view: QueryView,
        q_left: Counter[str],
        c_left: Counter[str],
        cbag: Counter[str],
        verbs: list[str],
        cparts: frozenset[str],
        mapping: dict[str, str],
        matched: list[tuple[str, str, str]],
    ) -> Counter[str]:
        """Match query words with candidate words, best evidence first; what is left of the query."""
        # Every possible pair with how good its evidence is; the best pairs are taken first,
        # so "take ... and put it" gives "put" (a synonym) the candidate's "place", not "take".
        pairs: list[tuple[int, float, str, str, str]] = []
        # a candidate verb the catalog says only with a source ("take the milk *out of* the
        # fridge"), where the query says none, is in another sense than any word of the query:
        # "return the milk to the fridge" is no way to take it out
        sourced = {v for v in c_left if v in verbs and not view.sources and self.other_sense(v, view.bag)}
        # a candidate verb said with its particle ("turn on") is that phrasal verb: another phrasal
        # verb that is a kind of the bare verb is no evidence ("fill up" is a kind of "turn" only
        # as "change state")
        wn = self.wordnet
        phrasal = {v for v in c_left if v in verbs and wn is not None and any(wn.is_verb(f"{v} {p}") for p in cparts)}
        for u in q_left:
            other = u in self.vocab and u in view.verbs and self.other_sense(u, view.bag)
            for v in c_left:
                if v in sourced:
                    continue
                how = self._same(u, v, cbag, verbs, other_sense=other) or self._same_phrasal(
                    u, v, view.particles, cparts, verb=u in view.verbs and v in verbs
                )
                # not the candidate's verb through a kind of it from a word after an article:
                # "the *shipping* area" names a place, it does not ship the pallet
                if how is not None and v in verbs and how in _KINDS and self._after_article(u, view):
                    continue
                if how in _KINDS and v in phrasal and " " in u and not any(u.endswith(f" {p}") for p in cparts):
                    continue
                if how is not None:
                    pairs.append((rank(how), -self.idf.get(u, 10.0), u, v, how))
        left_q = Counter(q_left)
        for _, _, u, v, how in sorted(pairs):
            if left_q[u] <= 0 or c_left[v] <= 0:
                continue
            take = min(left_q[u], c_left[v])
            left_q[u] -= take
            c_left[v] -= take
            mapping[u] = v
            matched.append((u, v, how))
        return left_q

    def _unmatched(
        self,
        left_q: Counter[str],
        view: QueryView,
        cbag: Counter[str],
        c_left: Counter[str],
        verbs: list[str],
        mapping: dict[str, str],
        matched: list[tuple[str, str, str]],
    ) -> list[str]:
        """The query words no pair took, explained where they can be (said again, a compound,
        packaging, a participle); the rest are conflicts."""
        conflicts: list[str] = []
        for u in sorted(w for w, n in left_q.items() if n > 0):
            glued_parts = glued(u, c_left)
            # said again ("... then close the microwave" for "... and close it"; "the wine
            # bottle on the *wine* rack")
            if u in cbag or any(u in w.split() for w in cbag if " " in w and view.bag[w] > 0):
                matched.append((u, u, "said again"))
            elif (v := self._modifier_for(u, c_left)) is not None:
                c_left[v] -= 1
                mapping[u] = v
                matched.append((u, v, "a compound named by its first word"))
            elif glued_parts:
                for v in glued_parts:
                    c_left[v] -= 1
                mapping[u] = JOIN.join(glued_parts)
                matched.append((u, " + ".join(glued_parts), "compound"))
            elif " " in u:
                conflicts.extend(self._split(u, cbag, c_left, mapping, matched))
            elif self._packaging(u, view.sequence, mapping, cbag, c_left, verbs, view.raw):
                matched.append((u, "", "packaging"))
            elif self._participle(u, view):
                matched.append((u, "", "describes where the object is"))
            elif (v := self._undone(u, verbs, mapping, view.bag)) is not None:
                matched.append((u, v, "what the undoing verb undoes"))
            elif (v := self._named_with(u, view.sequence, mapping, cbag)) is not None:
                matched.append((u, v, "the modifier of another of its names"))
            elif (v := self._result_again(u, view, verbs, mapping)) is not None:
                matched.append((u, v, "the verb's result said again"))
            else:
                conflicts.append(u)
        return conflicts

    def _counted(
        self, conflicts: list[str], view: QueryView, index: int, matched: list[tuple[str, str, str]]
    ) -> list[str]:
        """ "stack the *two* blocks" for "stack the blocks": a count the catalog never uses,
        before a noun the candidate names in the plural without one, says nothing new ("the
        two red blocks" for "the red block" is another task)."""
        raw = self._raws[index] if index < len(self._raws) else []
        out: list[str] = []
        for u in conflicts:
            if u in NUMBERS and u not in ("zero", "one") and u not in self.vocab:
                k = next((i for i, t in enumerate(view.raw) if self._unit(t) == u), None)
                after = view.raw[k + 1] if k is not None and k + 1 < len(view.raw) else ""
                if after and after in raw and self._singular(after) != after:
                    matched.append((u, "", "a count of what the candidate names in the plural"))
                    continue
            out.append(u)
        return out

    def _modifier_for(self, u: str, c_left: Counter[str]) -> str | None:
        """ "move the pallet to staging" for "... to the staging area": the candidate's
        compound left unmatched whose first word the query says, where no other catalog word
        starts with it."""
        if " " in u or u in RELATIONS or u in NUMBERS:
            return None
        hits = [v for v, n in c_left.items() if n > 0 and " " in v and v.split()[0] == u]
        if len(hits) != 1:
            return None
        if sum(1 for w in self.vocab if w == u or w.split()[0] == u) > 1:
            return None
        return hits[0]

    def _unsaid(self, view: QueryView, cbag: Counter[str], c_rest: set[str], mapping: dict[str, str]) -> list[str]:
        """A candidate attribute the query leaves out, while naming another of the same
        object's: "the white mug" for "the yellow and white mug" may be the other mug."""
        said = {mapping.get(w, w) for w in view.bag}
        unsaid = [v for v in sorted(c_rest - said) if self._attribute(v)]
        if not any(self._attribute(w) for w in said & set(cbag)):
            unsaid = []
        return unsaid

    def _forgive(
        self,
        conflicts: list[str],
        c_rest: set[str],
        view: QueryView,
        seq: list[str],
        cverbs: list[str],
        mapping: dict[str, str],
        matched: list[tuple[str, str, str]],
        score: float,
    ) -> list[str]:
        """Query words that do not change the task although they match no candidate word.

        * A relation the candidate has no other relation in place of ("sweep the floor *in*
          the kitchen" for "sweep the kitchen floor").
        * A manner verb before the candidate's own verb ("*pull* the drawer open", "*shrink*
          wrap the pallet"): the query's first word, a verb, when the candidate's first word
          is named later in the query.
        * With ``unseen_verbs``: verbs the catalog never uses (or uses only in tasks that
          share nothing with the candidate) standing, in a verb's place and in order, for the
          candidate's verbs where the catalog never contrasts those with another, when those
          verbs are all that differs (numbers aside) and the sentences are close
          (``verb_cosine``): "grab the book and place it ..." for "pick up the book and place
          it ...", "pick up the butter and drop it in the basket" for "... and place it in
          the basket". Not an antonym ("pull" for "push"), nor a verb of changing or
          making ("dry the frying pan" is not "wash the frying pan": :data:`CHANGE_CLASSES`).
        """
        wn = self.wordnet
        out: list[str] = []
        cand_relations = {w for w in c_rest if w in RELATIONS}
        first = view.sequence[0] if view.sequence else None
        for u in conflicts:
            if u in RELATIONS and not cand_relations:
                continue
            if (
                wn is not None
                and u == first
                and seq
                and len(view.clauses) == 1
                and wn.is_verb(u)
                and seq[0] not in c_rest
                and self._resultative(seq[0], view, mapping)
            ):
                matched.append((u, "", "manner verb"))
                continue
            out.append(u)
        if self.unseen_verbs and wn is not None and out and score >= self.verb_cosine:
            pairs = self._unseen_verbs(out, c_rest, view, cverbs, Counter(seq))
            if pairs:
                for u, v in pairs:
                    mapping[u] = v
                    matched.append((u, v, f"unseen verb for a verb the catalog never contrasts, cosine {score:.3f}"))
                return []
        return out

    def _unseen_verbs(
        self, out: list[str], c_rest: set[str], view: QueryView, cverbs: list[str], cbag: Counter[str]
    ) -> list[tuple[str, str]]:
        """The query's unmatched verbs paired in order with the candidate's unmatched verbs
        (see :meth:`_forgive`), or [] when any of them does not qualify."""
        wn = self.wordnet
        qverbs = view.verbs
        if wn is None or not set(out) <= set(qverbs):
            return []
        todo = sorted(set(out), key=qverbs.index)
        open_c = [v for v in dict.fromkeys(cverbs) if v in c_rest]
        if len(todo) != len(open_c) or c_rest - RELATIONS - NUMBERS != set(open_c):
            return []
        pairs = list(zip(todo, open_c, strict=True))
        for u, v in pairs:
            used_nearby = u in self.vocab and not self._apart(u, cbag) and not self._general(u)
            if (
                used_nearby
                or wn.first_verb_class(u) in self.CHANGE_CLASSES
                or self.contrasts.get(v)
                or not wn.is_verb(u)
                or not (wn.is_verb(v) or " " in v)
                or wn.relation(u, v, senses=self.senses) == "antonym"
                or (not view.sources and self.other_sense(v, view.bag))  # taking out, from nowhere
            ):
                return []
        return pairs

    def _general(self, u: str) -> bool:
        """A verb the catalog puts in front of many tasks' objects ("put"): it names no one
        action of its own there, so it may stand for a verb the catalog never contrasts."""
        return len(self._postings.get(u, ())) >= self.GENERAL_VERB_TASKS

    def _resultative(self, verb: str, view: QueryView, mapping: dict[str, str]) -> bool:
        """Whether the query names the candidate's verb after its own first word, other than as
        a modifier ("pull the drawer *open*", "cut *open* the box"; not "separate the *stacked* blocks")."""
        later = [w for w in view.sequence[1:] if mapping.get(w, w).split(JOIN)[0] == verb]
        if not later:
            return False
        wn = self.wordnet
        for k, tok in enumerate(view.raw):
            if k and (tok == later[0] or self._singular(tok) == later[0]):
                if view.raw[k - 1] in english.DETERMINERS:
                    return False
                # right after the manner verb ("shrink wrap"), its purpose ("put the towel on the
                # rack *to hang*"), or a result said as an adjective ("pull the drawer open");
                # not a noun ("break up the block *stack*")
                return (
                    k == 1
                    or view.raw[k - 1] == "to"
                    or (wn is not None and any(pos in ("a", "s") for _, pos in wn.lemmas(tok)))
                )
        return True

    def _attribute(self, v: str) -> bool:
        """An adjective the catalog uses to tell some tasks apart (in under half of them)."""
        wn = self.wordnet
        if wn is None or " " in v or v in RELATIONS or v in NUMBERS:
            return False
        if not any(pos == "a" for _, pos in wn.lemmas(v)):
            return False
        df = len(self._postings.get(v, ()))
        return 0 < df < len(self._bags) / 2

    def _split(
        self,
        u: str,
        cbag: Counter[str],
        c_left: Counter[str],
        mapping: dict[str, str],
        matched: list[tuple[str, str, str]],
    ) -> list[str]:
        """A compound the candidate does not name as a whole, word by word: "sliding door" is
        "slide" + "door"; "ketchup bottle" is "ketchup" in its packaging (a WordNet kind of
        container after a word the candidate names); "coffee mug" leaves "coffee" unmatched."""
        wn = self.wordnet
        parts = u.split()
        left: list[str] = []
        hit: list[str] = []
        for k, part in enumerate(parts):
            if part in english.FUNCTION_WORDS:  # "stack up", "wash up": the particle says nothing
                continue
            part = self._singular(part)
            v = next((w for w in sorted(c_left) if c_left[w] > 0 and self._same(part, w, cbag)), None)
            if v is None:  # a word the query also says elsewhere ("move the sliding door": "slide")
                v = next((w for w in sorted(cbag) if self._same(part, w, cbag)), None)
            if v is not None:
                if c_left[v] > 0:
                    c_left[v] -= 1
                hit.append(v)
                continue
            if k > 0 and hit and wn is not None and wn.is_kind_of(part, "container"):
                matched.append((part, "", "packaging"))
                continue
            left.append(part)
        if hit:
            mapping[u] = JOIN.join(hit)
            matched.append((u, " + ".join(hit), "compound, word by word"))
        return left if hit else [u]

    def _packaging(
        self,
        u: str,
        sequence: list[str],
        mapping: dict[str, str],
        cbag: Counter[str],
        c_left: Counter[str],
        verbs: Collection[str] = (),
        raw: list[str] | None = None,
    ) -> bool:
        """ "the milk carton" is the milk: a kind of container right after an object the candidate
        names, where the candidate has no object left that it could stand for ("the crates" for
        "the boxes" is another object; its verbs may be left, another word may stand for them)."""
        wn = self.wordnet
        if wn is None or u not in sequence or sequence.index(u) < 1:
            return False
        if any(n > 0 and w not in RELATIONS and w not in NUMBERS and w not in verbs for w, n in c_left.items()):
            return False
        k = sequence.index(u)
        # "the milk carton", or "the carton of milk" (the object after "of")
        beside = [sequence[k - 1]] if k > 1 else []
        if raw is not None and u in raw:
            j = raw.index(u) + 1
            # not a thing the catalog names itself ("the bowl of ketchup" where bowls are objects)
            if j < len(raw) and raw[j] == "of" and k + 1 < len(sequence) and u not in self.vocab:
                beside.append(sequence[k + 1])
        named = any(mapping.get(w, w).split(JOIN)[0] in cbag for w in beside)
        return named and wn.is_kind_of(u, "container")

    def _result_again(self, u: str, view: QueryView, verbs: list[str], mapping: dict[str, str]) -> str | None:
        """ "seal the box *shut*": a word after the verb that WordNet relates to the candidate's
        verb, which the query already says, repeats what that verb does."""
        wn = self.wordnet
        if wn is None or u in view.verbs or u not in view.raw:
            return None
        k = view.raw.index(u)
        # right after the object ("the box shut"), not a modifier after an article ("the front compartment")
        if k == 0 or view.raw[k - 1] in english.FUNCTION_WORDS or view.raw[k - 1] in english.RELATION_WORDS:
            return None
        said = {mapping.get(w, w) for w in view.verbs}
        for v in verbs:
            if v in said and wn.relation(u, v, senses=self.senses) in ("synonym", "hypernym", "hyponym"):
                return v
        return None

    def _instrument_verb(self, view: QueryView, index: int, cbag: Counter[str]) -> str | None:
        """ "tape up the box" for "seal the box with tape": the query's verb is the noun the
        candidate does its verb *with*, so it says that verb too."""
        raw = self._raws[index] if index < len(self._raws) else []
        if not view.verbs or view.verbs[0] not in cbag:
            return None
        tool = view.verbs[0]
        for k, t in enumerate(raw):
            if t == "with":
                after = [x for x in raw[k + 1 :] if x not in english.DETERMINERS]
                if after and self._unit(after[0]) == tool:
                    return tool
        return None

    def _named_with(self, u: str, sequence: list[str], mapping: dict[str, str], cbag: Counter[str]) -> str | None:
        """ "the *weighing* scale" for "the scale": a modifier before a candidate noun that one of
        that noun's WordNet synonyms carries ("weighing machine"), so it says nothing new."""
        wn = self.wordnet
        if wn is None or u not in sequence:
            return None
        k = sequence.index(u)
        if k + 1 >= len(sequence):
            return None
        noun = mapping.get(sequence[k + 1], sequence[k + 1]).split(JOIN)[0]
        if noun not in cbag or noun in RELATIONS:
            return None
        prefix = u + " "
        if any(m.startswith(prefix) for s in wn.synsets(noun) for m in wn.members(s)):
            return noun
        return None

    def _undone(self, u: str, verbs: list[str], mapping: dict[str, str], qbag: Counter[str]) -> str | None:
        """ "take *the stacked blocks* apart", "*the stack* of blocks" for "unstack the blocks":
        where the query's verb is the candidate's "un-" verb, the query may name what that verb
        undoes (the verb "stack" in any form, or its noun)."""
        wn = self.wordnet
        if wn is None:
            return None
        said = set(mapping.values()) | {w for w, n in qbag.items() if n > 0}
        for v in verbs:
            if (
                v.startswith("un")
                and v in said
                and (
                    v[2:] in {lemma for lemma, _ in wn.lemmas(u)} or wn.relation(u, v[2:]) == "synonym"  # "the pile"
                )
            ):
                return v
        return None

    def _participle(self, u: str, view: QueryView) -> bool:
        """ "the black bowl *sitting* next to the plate", "the bowl *that sits* on the box": a
        verb's -ing form after an object, or a verb after "that"/"which", before a relation
        describes where the object is, not an action."""
        wn = self.wordnet
        if wn is None or not wn.is_verb(u):
            return False
        raw = view.raw
        k = next((i for i, t in enumerate(raw) if t == u or self._singular(t) == u), None)
        if k is None or not 0 < k < len(raw) - 1 or self._unit(raw[k + 1]) not in RELATIONS:
            return False
        before = raw[k - 1]
        if before in english.RELATIVES:
            return True
        if k > 1 and raw[k - 2] in english.RELATIVES and before in english.FUNCTION_WORDS:  # "that is sitting"
            return True
        # "the bowl sitting on", "the barcode printed on": a participle after its noun
        return u.endswith(("ing", "ed")) and before not in english.FUNCTION_WORDS

    def coverage(self, query: Counter[str], cand: Counter[str]) -> float:
        total = sum(self.weight(w) * k for w, k in cand.items())
        if total <= 0:
            return 1.0
        return sum(self.weight(w) * min(query[w], k) for w, k in cand.items()) / total
