"""Word-level view of instructions: bags of canonical content words, goal clauses, spelling correction."""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

from manager.router.lexicon import Lexicon

#: Commas and semicolons end a goal clause (normalization drops them, so they are read as "then").
CLAUSE_PUNCT = re.compile(r"[,;:]")
_CLAUSE_JOINS = frozenset({"and", "then"})
_SOURCE_WORDS = frozenset({"off", "out"})
_PLACE_WORDS = frozenset(
    {
        "on",
        "in",
        "into",
        "onto",
        "inside",
        "to",
        "at",
        "next",
        "beside",
        "near",
        "from",
        "under",
        "behind",
        "over",
        "off",
        "out",
        "right",
        "left",
        "front",
    }
)


@dataclass
class QueryView:
    """The query's words, computed once per route: units, goal clauses, particles said."""

    bag: Counter[str]
    clauses: list[Counter[str]]
    particles: frozenset[str] = frozenset()
    sequence: list[str] = field(default_factory=list)
    raw: list[str] = field(default_factory=list)
    verbs: list[str] = field(default_factory=list)  # the units in a verb's place, in order
    sources: int = 0  # source relations dropped from clauses another clause follows ("take it *off* X and ...")


@dataclass
class Alignment:
    """The query's words in a candidate's terms, and the query words that fit none of its words."""

    bag: Counter[str]
    clauses: list[Counter[str]]
    conflicts: list[str] = field(default_factory=list)
    matched: list[tuple[str, str, str]] = field(default_factory=list)  # (query word, candidate word, how)
    unsaid: list[str] = field(default_factory=list)  # candidate attributes the query must name and does not
    swapped: bool = False  # the candidate's words, bound to other places


def _stem(word: str) -> str:
    """Plural and -ing endings only: enough for "pots"/"pot", "turning"/"turn"."""
    if len(word) > 4 and word.endswith("ies"):
        return word[:-3] + "y"
    if len(word) > 4 and word.endswith(("ches", "shes", "xes", "sses")):
        return word[:-2]
    if len(word) > 3 and word.endswith("s") and not word.endswith(("ss", "us", "is")):
        return word[:-1]
    if len(word) >= 7 and word.endswith("ing"):
        return word[:-3]
    return word


def _osa_distance(a: str, b: str, limit: int) -> int:
    """Optimal string alignment distance (edits and adjacent swaps), early exit past ``limit``."""
    if abs(len(a) - len(b)) > limit:
        return limit + 1
    prev2: list[int] = []
    prev = list(range(len(b) + 1))
    for i in range(1, len(a) + 1):
        cur = [i] + [0] * len(b)
        for j in range(1, len(b) + 1):
            cost = 0 if a[i - 1] == b[j - 1] else 1
            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + cost)
            if i > 1 and j > 1 and a[i - 1] == b[j - 2] and a[i - 2] == b[j - 1]:
                cur[j] = min(cur[j], prev2[j - 2] + 1)
        if min(cur) > limit:
            return limit + 1
        prev2, prev = prev, cur
    return prev[-1]


def nearest_spelling(word: str, pool: Iterable[str]) -> str | None:
    """The one word of ``pool`` within typing distance of ``word`` (1 edit under 8 letters, else 2), or None."""
    limit = 1 if len(word) < 8 else 2
    near = {v for v in pool if abs(len(v) - len(word)) <= limit and _osa_distance(word, v, limit) <= limit}
    return next(iter(near)) if len(near) == 1 else None


_VOWELS = frozenset("aeiou")


def _skeleton(word: str) -> str:
    return word[0] + "".join(c for c in word[1:] if c not in _VOWELS)


def unabbreviate(word: str, pool: Iterable[str]) -> str | None:
    """A word typed without its vowels ("nxt", "bx", "drwr") is the one word of ``pool`` whose
    consonants it is (first letter kept), or None."""
    if len(word) < 2 or not word.isalpha() or any(c in _VOWELS for c in word[1:]):
        return None
    hits = {v for v in pool if len(v) > len(word) and v.isalpha() and _skeleton(v) == word}
    return next(iter(hits)) if len(hits) == 1 else None


class Analyzer:
    """Turns text into bags of canonical content words, knowing the catalog's vocabulary.

    Also the spelling corrector: a query word the lexicon and the catalog do not know,
    one edit (two for long words) from exactly one catalog word, is that word. MiniLM is
    brittle on typos ("turn on the stvoe" scores 0.38 against "turn on the stove"), so the
    corrected text is what gets embedded.
    """

    def __init__(self, lexicon: Lexicon) -> None:
        self.lex = lexicon
        self.vocab: frozenset[str] = frozenset()  # canonical content words of the catalog
        self.surface: frozenset[str] = frozenset()  # raw tokens of the catalog
        self.known: frozenset[str] = frozenset()
        self.idf: dict[str, float] = {}
        self._typo_cache: dict[str, str | None] = {}

    def tokens(self, normalized: str) -> list[str]:
        text = f" {normalized} "
        for phrase, repl in self.lex.phrases:
            text = text.replace(f" {phrase} ", f" {repl} ")
        out = []
        for tok in text.split():
            if tok in self.lex.stopwords:
                continue
            tok = self.lex.synonyms.get(tok, tok)
            stem = _stem(tok)
            stem = self.lex.synonyms.get(stem, stem)
            if stem in self.lex.stopwords:
                continue
            out.append(stem)
        return out

    def bag(self, normalized: str) -> Counter[str]:
        return Counter(self.tokens(normalized))

    def clauses(self, normalized: str) -> list[Counter[str]]:
        """Goal clauses: split at "and"/"then" (and commas, see ``clause_text``) once the
        clause has named a place.

        "put the white mug on the left plate and put the yellow and white mug on the right
        plate" -> two clauses; "put both the alphabet soup and the cream cheese box in the
        basket" -> one (no place before the "and"). Lets the router see *which* object goes
        *where*, which a bag of words cannot.
        """
        text = f" {normalized} "
        for phrase, repl in self.lex.phrases:
            text = text.replace(f" {phrase} ", f" {repl} ")
        parts: list[list[str]] = [[]]
        for tok in text.split():
            if tok in _CLAUSE_JOINS and parts[-1] and any(t in _PLACE_WORDS for t in parts[-1]):
                parts.append([])
                continue
            parts[-1].append(tok)
        return [b for b in (self.bag(" ".join(p)) for p in parts) if b]

    def query_view(self, clause_normalized: str) -> QueryView:
        """The query's bag and clauses. "off"/"out" in a clause that another clause follows
        name where to pick from ("take the bowl off the stove and put it on the plate"), not
        a goal, so only a final "off"/"out" ("take both pots off the stove") counts."""
        clauses = self.clauses(clause_normalized)
        bag: Counter[str] = Counter()
        for k, c in enumerate(clauses):
            if k < len(clauses) - 1:
                c = Counter({w: n for w, n in c.items() if w not in _SOURCE_WORDS})
                clauses[k] = c
            bag.update(c)
        return QueryView(bag, [c for c in clauses if c])

    def align(self, view: QueryView, cbag: Counter[str], index: int, score: float = 1.0) -> Alignment:
        """The lexicon's words are already canonical: the query is compared as it is."""
        return Alignment(view.bag, view.clauses, self.contradictions(view.bag, cbag))

    @staticmethod
    def unsupported_clauses(
        qbag: Counter[str], c_clauses: list[Counter[str]], cbag: Counter[str]
    ) -> list[Counter[str]]:
        """Candidate goal clauses the query says nothing of (beyond what other clauses explain).

        "put the black bowl on top of the wooden cabinet" names the source clause of "pick up
        the black bowl on the wooden cabinet and place it on the plate" and not its goal.
        """
        if len(c_clauses) < 2:
            return []
        return [cc for cc in c_clauses if not any(qbag[w] > cbag[w] - k for w, k in cc.items())]

    def set_catalog(self, normalized: Sequence[str], bags: Sequence[Counter[str]]) -> None:
        vocab: set[str] = set()
        df: Counter[str] = Counter()
        for bag in bags:
            vocab.update(bag)
            df.update(set(bag))
        self.vocab = frozenset(vocab)
        self.surface = frozenset(t for n in normalized for t in n.split())
        lex = self.lex
        phrase_words = {w for phrase, repl in lex.phrases for w in (*phrase.split(), *repl.split())}
        self.known = frozenset(
            self.surface
            | self.vocab
            | lex.stopwords
            | set(lex.synonyms)
            | set(lex.synonyms.values())
            | phrase_words
            | lex.critical
            | lex.weak
        )
        n = max(1, len(bags))
        # Rare words tell tasks apart; "bowl" (in 16 of 40 LIBERO tasks) matters less than "yellow".
        self.idf = {w: math.log((n + 1) / (c + 0.5)) for w, c in df.items()}
        self._typo_cache.clear()

    def _correct_word(self, word: str) -> str | None:
        if word in self._typo_cache:
            return self._typo_cache[word]
        result = nearest_spelling(word, self.surface) if len(word) >= 4 and not word.isdigit() else None
        if len(self._typo_cache) > 10_000:
            self._typo_cache.clear()
        self._typo_cache[word] = result
        return result

    def correct(self, normalized: str) -> tuple[str, list[tuple[str, str]]]:
        """The query with unknown words spelled as the catalog spells them, and what changed."""
        out, fixes = [], []
        for tok in normalized.split():
            if tok not in self.known:
                fixed = self._correct_word(tok)
                if fixed is not None:
                    fixes.append((tok, fixed))
                    tok = fixed
            out.append(tok)
        return " ".join(out), fixes

    def contradictions(self, query: Counter[str], cand: Counter[str]) -> list[str]:
        """Query words with a meaning in this domain that the candidate lacks."""
        return sorted(
            w for w in query if w not in cand and w not in self.lex.weak and (w in self.vocab or w in self.lex.critical)
        )

    def coverage(self, query: Counter[str], cand: Counter[str]) -> float:
        """Share of the candidate's content words (idf-weighted, with multiplicity) the query names."""
        total = sum(self.idf.get(w, 1.0) * k for w, k in cand.items())
        if total <= 0:
            return 1.0
        return sum(self.idf.get(w, 1.0) * min(query[w], k) for w, k in cand.items()) / total

    @staticmethod
    def misbound(
        q_clauses: list[Counter[str]], c_clauses: list[Counter[str]], qbag: Counter[str], cbag: Counter[str]
    ) -> list[str]:
        """Words the query puts in a different goal clause than the candidate does.

        For every query clause there must be a candidate clause it does not contradict,
        where a word contradicts if the candidate has it only in *another* clause (and the
        query does not simply repeat it: "... and close the drawer" re-mentions "drawer").
        "the white mug on the right plate and the yellow and white mug on the left plate"
        is the catalog's task with the plates swapped: same words, other goal.
        """
        if len(q_clauses) < 2 or len(c_clauses) < 2:
            return []
        bad: list[str] = []
        for qc in q_clauses:
            best: list[str] | None = None
            for cc in c_clauses:
                wrong = sorted(w for w in qc if w not in cc and cbag[w] > 0 and qbag[w] <= cbag[w])
                if best is None or len(wrong) < len(best):
                    best = wrong
                if not wrong:
                    break
            if best:
                bad.extend(best)
        return sorted(set(bad))
