"""Word units of instructions: what the word check compares, before any alignment.

An instruction becomes a sequence of *units*: content words after closed-class English is
dropped (:mod:`manager.router.english`), prepositions folded to their relation, number
words and digits made one, plurals folded, and multi-word lemmas joined ("light bulb",
"pick up", "trash can" where WordNet or the catalog knows them as one). Also the spelling
corrector: an unknown word one edit from exactly one catalog word is that word.

The units depend on the catalog (its vocabulary joins compounds it writes in one word),
so :class:`WordUnits` holds the catalog's vocabulary and surface forms;
:class:`~manager.router.alignment.AlignmentAnalyzer` adds the catalog's statistics and the
alignment of a query with a candidate.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

from manager.router import constructions, english
from manager.router.analyzer import QueryView, _osa_distance, nearest_spelling, unabbreviate
from manager.router.wordnet import WordNet, get_wordnet

RELATIONS = frozenset(english.RELATION_WORDS.values())
NUMBERS = frozenset(english.NUMBER_WORDS.values())
PLACE = RELATIONS | {"front", "left", "right"}


class WordUnits:
    """Tokenisation into units and spelling correction, knowing the catalog's words."""

    def __init__(self, *, wordnet: Callable[[], WordNet] | None = get_wordnet) -> None:
        self._wordnet_loader = wordnet
        self._wn: WordNet | None = None
        self.vocab: frozenset[str] = frozenset()
        self.surface: frozenset[str] = frozenset()
        self._unspaced: dict[str, str] = {}
        self._typo_cache: dict[str, str | None] = {}
        self._raw_cache: dict[str, tuple[str, ...]] = {}
        self.catalog_verbs: frozenset[str] = frozenset()  # each catalog instruction's first word
        self._compounds: dict[tuple[str, ...], str] = {}
        self._compounds_for: frozenset[str] | None = None
        self._by_head: dict[str, tuple[str, ...]] = {}
        self._names: frozenset[str] = frozenset()
        self._names_for: frozenset[str] | None = None
        self._by_head_for: frozenset[str] | None = None
        self._unit_cache: dict[tuple[tuple[str, ...], int], tuple[str, ...]] = {}

    # ------------------------------------------------------------------ words
    @property
    def wordnet(self) -> WordNet | None:
        if self._wn is None and self._wordnet_loader is not None:
            self._wn = self._wordnet_loader()
        return self._wn

    def _raw(self, normalized: str) -> list[str]:
        # A catalog is read several ways (bags, clauses, keys, verbs) and robots repeat
        # instructions: the same text gives the same tokens for one catalog surface.
        hit = self._raw_cache.get(normalized)
        if hit is not None:
            return list(hit)
        toks = self._compute_raw(normalized)
        if len(self._raw_cache) > 100_000:
            self._raw_cache.clear()
        self._raw_cache[normalized] = tuple(toks)
        return toks

    def _compute_raw(self, normalized: str) -> list[str]:
        toks = english.powered(english.held(english.american(english.fold_phrases(normalized).split(), self.surface)))
        return constructions.rewrite(toks, self.wordnet, self.surface, self.catalog_verbs)

    @staticmethod
    def _unit(tok: str) -> str | None:
        if tok in english.FUNCTION_WORDS:
            return None
        if tok in english.RELATION_WORDS:
            return english.RELATION_WORDS[tok]
        tok = english.NUMBER_WORDS.get(tok, tok)
        return english.direction(tok)

    def tokens(self, normalized: str) -> list[str]:
        return self._units(self._raw(normalized))

    def _units(self, raw: list[str]) -> list[str]:
        # A catalog is analysed several ways (bag, clauses, sequence, clause keys) and robots
        # repeat instructions: the same words give the same units, so they are computed once.
        key = (tuple(raw), len(self.vocab))
        hit = self._unit_cache.get(key)
        if hit is not None:
            return list(hit)
        units = self._compute_units(raw)
        if len(self._unit_cache) > 100_000:
            self._unit_cache.clear()
        self._unit_cache[key] = tuple(units)
        return units

    def _compute_units(self, raw: list[str]) -> list[str]:
        joined = self._join_raw(raw)
        units: list[str] = []
        for tok in joined:
            u = tok if " " in tok else self._unit(tok)
            if u is not None:
                units.append(u)
        return self._glue(units)

    def _join_raw(self, toks: list[str]) -> list[str]:
        """Adjacent words WordNet knows as one lemma become one unit ("light bulb", "trash can",
        "pick up"), before function words are dropped ("can" is one in "could you"); "a bottle
        of wine" is the "wine bottle" where that is one lemma or a catalog word."""
        wn = self.wordnet
        if wn is None:
            return toks
        out: list[str] = []
        i = 0
        while i < len(toks):
            a = toks[i]
            if i + 2 < len(toks) and toks[i + 1] == "of" and a not in english.FUNCTION_WORDS:
                k = i + 2
                while k < len(toks) and toks[k] in english.DETERMINERS:
                    k += 1
                if k < len(toks):
                    flipped = self._lemma(f"{toks[k]} {_plural(a)}")
                    if flipped is not None:
                        out.append(flipped)
                        i = k + 1
                        continue
            if i + 2 < len(toks) and not any(
                t in english.FUNCTION_WORDS or t in english.RELATION_WORDS or t.isdigit() for t in toks[i : i + 3]
            ):
                # "dining room table": WordNet writes it "dining-room table"
                a3, b3, c3 = toks[i : i + 3]
                three = next(
                    (x for f in (f"{a3}-{b3} {c3}", f"{a3} {b3}-{c3}") for x, _ in wn.lemmas(f) if " " in x), None
                )
                if three is not None:
                    out.append(three)
                    i += 3
                    continue
            if i + 1 < len(toks):
                b = toks[i + 1]
                b_ok = b not in english.FUNCTION_WORDS or b in english.PARTICLES or b == "can"
                if not (
                    a in english.FUNCTION_WORDS
                    or a in english.RELATION_WORDS
                    or b in english.RELATION_WORDS
                    or a.isdigit()
                    or b.isdigit()
                    or not b_ok
                ):
                    lemma = self._lemma(f"{a} {b}")
                    if lemma is not None:
                        out.append(lemma)
                        i += 2
                        continue
            out.append(a)
            i += 1
        return out

    def _lemma(self, spaced: str) -> str | None:
        if spaced in self.vocab:
            return spaced
        wn = self.wordnet
        if wn is None:
            return None
        hit = next((x for x, _ in wn.lemmas(spaced) if " " in x), None)
        if hit is None and " " in spaced:
            # "fry pan" is the catalog's "frying pan": the same words up to inflection
            hit = self._catalog_compounds().get(self._bases(spaced))
        if hit is None and " " in spaced:
            hit = self._variant_compound(spaced, wn)
        if hit is None and " " in spaced:
            # "picked up" is "pick up": WordNet inflects a phrasal verb's first word only.
            head, rest = spaced.split(" ", 1)
            for base in dict.fromkeys(x for x, pos in wn.lemmas(head) if pos == "v" and x != head):
                phrase = f"{base} {rest}"
                if phrase in self.vocab or any(pos == "v" for _, pos in wn.lemmas(phrase)):
                    return phrase
        return hit

    def _variant_compound(self, spaced: str, wn: WordNet) -> str | None:
        """ "barbeque sauce" is the catalog's "barbecue sauce": a catalog compound with the same
        head (or its device head: "coffee maker" for "coffee machine") whose other words are
        each the same or a spelling variant (a WordNet synonym at most two edits away)."""
        words = spaced.split()
        heads = self._catalog_compounds_by_head()
        for compound in (*heads.get(words[-1], ()), *heads.get(english.DEVICE_HEADS.get(words[-1], ""), ())):
            other = compound.split()
            if len(other) == len(words) and all(
                a == b or (_osa_distance(a, b, 2) <= 2 and wn.relation(a, b) == "synonym")
                for a, b in zip(words[:-1], other[:-1], strict=True)
            ):
                return compound
        return None

    def _catalog_compounds_by_head(self) -> dict[str, tuple[str, ...]]:
        if self._by_head_for is not self.vocab:
            heads: dict[str, list[str]] = {}
            for w in self.vocab:
                if " " in w:
                    heads.setdefault(w.split()[-1], []).append(w)
            self._by_head = {k: tuple(sorted(v)) for k, v in heads.items()}
            self._by_head_for = self.vocab
        return self._by_head

    def _bases(self, spaced: str) -> tuple[str, ...]:
        wn = self.wordnet
        out = []
        for w in spaced.split():
            forms = sorted({lemma for lemma, _ in wn.lemmas(w)}) if wn is not None else []
            out.append(forms[0] if forms else w)
        return tuple(out)

    def _catalog_compounds(self) -> dict[tuple[str, ...], str]:
        """The catalog's multi-word units by their words' base forms (computed once per catalog)."""
        if self._compounds_for is not self.vocab:
            self._compounds = {self._bases(w): w for w in self.vocab if " " in w}
            self._compounds_for = self.vocab
        return self._compounds

    def _glue(self, units: list[str]) -> list[str]:
        """Two words the catalog writes as one ("window sill" for "windowsill"); plurals folded."""
        out: list[str] = []
        i = 0
        while i < len(units):
            a = units[i]
            if i + 1 < len(units) and a not in RELATIONS and units[i + 1] not in RELATIONS:
                glued = self._unspaced.get(a + units[i + 1])
                if glued is not None:
                    out.append(glued)
                    i += 2
                    continue
            out.append(a if a in RELATIONS or " " in a else self._singular(a))
            i += 1
        return out

    def _singular(self, word: str) -> str:
        """ "blocks" -> "block", "boxes" -> "box"; a word WordNet knows keeps its form unless
        it is a noun plural ("glasses" stays, being a noun of its own; "goes" is no plural)."""
        wn = self.wordnet
        if wn is None or not wn.knows(word):
            return _plural(word)
        readings = wn.lemmas(word)
        if any(lemma == word and pos == "n" for lemma, pos in readings):
            return word
        return next((lemma for lemma, pos in readings if pos == "n" and lemma != word), word)

    def bag(self, normalized: str) -> Counter[str]:
        return Counter(self.tokens(normalized))

    def clauses(self, normalized: str) -> list[Counter[str]]:
        """Goal clauses: split at "and"/"then" once the clause has named a place."""
        return [b for b in (Counter(self._units(p)) for p in self._parts(self._raw(normalized))) if b]

    def _parts(self, raw: list[str]) -> list[list[str]]:
        """The tokens of each goal clause. A clause that is only a place put in front ("from
        rack two, take the red tote and ...") belongs to the clause after it."""
        parts: list[list[str]] = [[]]
        for tok in raw:
            if self.ends_clause(tok, parts[-1]):
                parts.append([])
                continue
            parts[-1].append(tok)
        merged: list[list[str]] = []
        for k, part in enumerate(parts):
            fronted = k > 0 and bool(parts[k - 1]) and parts[k - 1][0] in english.RELATION_WORDS
            if fronted and merged and merged[-1] is parts[k - 1]:
                merged[-1] = parts[k - 1] + part
            else:
                merged.append(part)
        return merged

    def ends_clause(self, tok: str, part: list[str]) -> bool:
        """Whether ``tok`` ("and", "then") ends the goal clause ``part``: once it has named a
        place, unless that place is the first of two "between" joins ("between the plate
        *and* the ramekin")."""
        if tok not in english.CLAUSE_JOINS or not any(self._unit(t) in PLACE for t in part):
            return False
        last = next((k for k in range(len(part) - 1, -1, -1) if self._unit(part[k]) in RELATIONS), None)
        return not (tok == "and" and last is not None and part[last] == "between" and "and" not in part[last:])

    @staticmethod
    def particles(normalized: str) -> frozenset[str]:
        # "into"/"onto" carry the particle of "put in"/"put on" as well as their relation
        folded = (english.RELATION_WORDS.get(t, t) if t in ("into", "onto") else t for t in normalized.split())
        return frozenset(t for t in folded if t in english.PARTICLES)

    def query_view(self, clause_normalized: str) -> QueryView:
        clauses = self.clauses(clause_normalized)
        particle = self._verb_particles(clause_normalized)
        bag: Counter[str] = Counter()
        sources = 0
        for k, c in enumerate(clauses):
            if k < len(clauses) - 1 and k not in particle:
                sources += sum(n for w, n in c.items() if w in english.SOURCE_RELATIONS)
                c = Counter({w: n for w, n in c.items() if w not in english.SOURCE_RELATIONS})
                clauses[k] = c
            bag.update(c)
        raw = self._raw(clause_normalized)
        return QueryView(
            bag,
            [c for c in clauses if c],
            self.particles(clause_normalized),
            # the units in order, from the same rewritten words as the clauses ("then" only joins)
            self._units([t for t in raw if t != "then"]),
            raw,
            self.verb_slots(raw),
            sources,
        )

    def verb_slots(self, raw: list[str]) -> list[str]:
        """The units in a verb's place, in order: the imperative's first word and the first
        word after each "and"/"then" that is no article or pronoun ("pick up the bowl and
        *place* it"; not "the alphabet soup and *the* tomato sauce")."""
        out: list[str] = []
        for k, tok in enumerate(raw):
            after_join = k == 0 or raw[k - 1] in english.CLAUSE_JOINS
            if after_join and tok not in english.FUNCTION_WORDS and tok not in english.RELATION_WORDS:
                units = self._units(raw[k : k + 2])
                if units:
                    out.append(units[0])
        return out

    def _verb_particles(self, normalized: str) -> set[int]:
        """Clauses whose "off"/"out" follows the verb ("turn off the stove and ..."): a polarity,
        not the place an object comes from ("take the bowl off the stove and ...")."""
        out: set[int] = set()
        for k, toks in enumerate(self._parts(self._raw(normalized))):  # split as :meth:`clauses` does
            content = [i for i, t in enumerate(toks) if t not in english.FUNCTION_WORDS]
            if content and content[0] + 1 < len(toks) and toks[content[0] + 1] in ("off", "out"):
                out.add(k)
        return out

    # ------------------------------------------------------------------ spelling
    def _known(self, tok: str) -> bool:
        if (
            tok in english.FUNCTION_WORDS
            or tok in english.RELATION_WORDS
            or tok in english.NUMBER_WORDS
            or tok in self.surface
        ):
            return True
        if english.direction(tok) != tok or tok.isdigit():
            return True
        wn = self.wordnet
        return wn is not None and wn.knows(tok)

    def _correct_word(self, word: str) -> str | None:
        if word in self._typo_cache:
            return self._typo_cache[word]
        result: str | None = None
        if len(word) >= 3 and not word.isdigit():
            # Short words are corrected only to function words: "teh" is "the", not a three-letter noun.
            result = nearest_spelling(word, self.surface if len(word) >= 4 else english.FUNCTION_WORDS)
        if result is None and len(word) == 3 and word.isalpha():
            # "pik" for "pick": a short word missing one letter of one catalog word
            result = nearest_spelling(word, [w for w in self.surface if len(w) == 4])
        if result is None:
            result = unabbreviate(word, self.surface)
        if result is None and len(word) >= 6:
            # "refridgerator": a misspelt word another name of a catalog thing ("refrigerator"
            # for the catalog's "fridge"); the word check then relates the two
            result = nearest_spelling(word, self._names_pool())
        if len(self._typo_cache) > 10_000:
            self._typo_cache.clear()
        self._typo_cache[word] = result
        return result

    def _names_pool(self) -> frozenset[str]:
        """Every other one-word name WordNet gives the catalog's words (see :meth:`WordNet.names`)."""
        if self._names_for is not self.surface:
            wn = self.wordnet
            pool = {n for w in self.surface for n in wn.names(w)} if wn is not None else set()
            # "trolly": a British word whose American form the catalog uses ("trolley", "cart")
            pool |= {gb for gb, us in english.BRITISH.items() if " " not in gb and set(us.split()) <= self.surface}
            self._names = frozenset(pool - self.surface)
            self._names_for = self.surface
        return self._names

    def correct(self, normalized: str) -> tuple[str, list[tuple[str, str]]]:
        out, fixes = [], []
        for tok in normalized.split():
            if not self._known(tok):
                fixed = self._correct_word(tok)
                if fixed is not None:
                    fixes.append((tok, fixed))
                    tok = fixed
            out.append(tok)
        return " ".join(out), fixes


def _plural(word: str) -> str:
    """Plural endings only ("pots" -> "pot", "boxes" -> "box"); WordNet's inflections do the rest."""
    if len(word) > 4 and word.endswith("ies"):
        return word[:-3] + "y"
    if len(word) > 4 and word.endswith(("ches", "shes", "xes", "sses")):
        return word[:-2]
    if len(word) > 3 and word.endswith("s") and not word.endswith(("ss", "us", "is")):
        return word[:-1]
    return word
