"""General English word relations from Princeton WordNet 3.0: synonyms, hypernyms, antonyms.

The router's word check must tell "the red cube" (a paraphrase of "the red block") from
"the red ball" (another object) on any robot's task list, with no word list written for
it. Embedding similarity cannot: measured on 100 word pairs from four domains, MiniLM
and all-mpnet-base-v2 give synonyms and co-hyponyms the same mean cosine (mpnet 0.54 vs
0.53: cube/block 0.37, green/red 0.75, one/two 0.82), so no threshold separates "the same
thing" from "another thing of the same kind". WordNet encodes exactly that difference:
words that share a synset or where one is a direct hypernym of the other name the same
thing (cube/block, fridge/refrigerator, put/place, raise/lift), while colours, numbers,
left/right, open/close are siblings or antonyms.

The database ships as ``manager/data/wordnet-3.0-lite.json.gz`` (lemmas with their
synsets in sense order, hypernym and antonym links, irregular inflections; glosses and
other pointers dropped), derived from the Princeton files by :func:`build` and shipped
with WordNet's licence (``manager/data/WORDNET_LICENSE``). It is loaded once per process,
on the first query that needs it.

    python -m manager.router.wordnet build WORDNET_DIR manager/data/wordnet-3.0-lite.json.gz

where WORDNET_DIR holds Princeton's ``data.*``, ``index.*`` and ``*.exc`` files.
"""

from __future__ import annotations

import gzip
import json
import sys
import threading
from functools import lru_cache
from pathlib import Path
from typing import Any

DATA = Path(__file__).resolve().parents[1] / "data" / "wordnet-3.0-lite.json.gz"
#: WordNet's lexicographer files, by number (lexnames(5WN)).
LEXNAMES = (  # noqa: SIM905
    "adj.all adj.pert adv.all noun.Tops noun.act noun.animal noun.artifact noun.attribute noun.body "
    "noun.cognition noun.communication noun.event noun.feeling noun.food noun.group noun.location "
    "noun.motive noun.object noun.person noun.phenomenon noun.plant noun.possession noun.process "
    "noun.quantity noun.relation noun.shape noun.state noun.substance noun.time verb.body verb.change "
    "verb.cognition verb.communication verb.competition verb.consumption verb.contact verb.creation "
    "verb.emotion verb.motion verb.perception verb.possession verb.social verb.stative verb.weather adj.ppl"
).split()
_POS = {"n": "noun", "v": "verb", "a": "adj", "r": "adv"}

#: Inflection rules (WordNet's "morphy"): suffix -> replacement, per part of speech.
_RULES: dict[str, tuple[tuple[str, str], ...]] = {
    "n": (
        ("s", ""),
        ("ses", "s"),
        ("xes", "x"),
        ("zes", "z"),
        ("ches", "ch"),
        ("shes", "sh"),
        ("men", "man"),
        ("ies", "y"),
    ),
    "v": (("s", ""), ("ies", "y"), ("es", "e"), ("es", ""), ("ed", "e"), ("ed", ""), ("ing", "e"), ("ing", "")),
    "a": (("er", ""), ("est", ""), ("er", "e"), ("est", "e")),
    "r": (),
}


class WordNet:
    """Lemma lookup and the relations the router asks about. Thread-safe, read-only."""

    def __init__(self, path: Path = DATA) -> None:
        with gzip.open(path, "rt", encoding="utf-8") as fh:
            raw = json.load(fh)
        self._lemmas: dict[str, str] = raw["lemmas"]  # lemma -> "n12,40 v7" (synset ids in sense order, per POS)
        self._hyper: list[str] = raw["hyper"]  # synset id -> "3,9" (hypernyms, instance hypernyms)
        self._anto: dict[str, str] = raw["anto"]  # synset id -> antonym synset ids
        self._exc: dict[str, dict[str, str]] = raw["exc"]  # pos -> inflected -> "base,base"
        # synset id -> lexicographer file ("verb.change", ...), two base-36 digits each
        self._lex: str = raw.get("lex", "")
        self.version: str = raw.get("version", "")
        self._members: dict[int, tuple[str, ...]] | None = None  # verb synset -> lemmas, built on first use
        self._pos: list[str] = [""] * len(self._hyper)
        for entry in self._lemmas.values():
            for part in entry.split():
                for x in part[1:].split(","):
                    self._pos[int(x)] = part[0]

    def knows(self, word: str) -> bool:
        return bool(self.lemmas(word))

    @lru_cache(maxsize=65536)  # noqa: B019  (one instance per process; the cache is the point)
    def lemmas(self, word: str) -> tuple[tuple[str, str], ...]:
        """(lemma, pos) pairs this surface form can be: "pots" -> ("pot", "n"); "closed" -> ("close", "v"), ..."""
        word = word.lower().strip()
        out: dict[tuple[str, str], None] = {}
        for pos in _POS:
            if self._has(word, pos):
                out[(word, pos)] = None
            for base in self._exc.get(pos, {}).get(word, "").split(","):
                if base and self._has(base, pos):
                    out[(base, pos)] = None
            for suffix, repl in _RULES[pos]:
                if word.endswith(suffix) and len(word) > len(suffix) + 1:
                    base = word[: len(word) - len(suffix)] + repl
                    if self._has(base, pos):
                        out[(base, pos)] = None
        return tuple(out)

    def _has(self, lemma: str, pos: str) -> bool:
        entry = self._lemmas.get(lemma)
        return entry is not None and any(part[0] == pos for part in entry.split())

    @lru_cache(maxsize=65536)  # noqa: B019
    def synsets(self, word: str, senses: int = 0) -> frozenset[int]:
        """Synset ids of every (lemma, pos) reading of ``word``; ``senses`` > 0 keeps only the
        first ``senses`` (most frequent) senses of each part of speech."""
        ids: set[int] = set()
        for lemma, pos in self.lemmas(word):
            for part in self._lemmas[lemma].split():
                if part[0] == pos:
                    found = [int(x) for x in part[1:].split(",")]
                    ids.update(found[:senses] if senses > 0 else found)
        return frozenset(ids)

    def pos_of(self, synset: int) -> str:
        return self._pos[synset]

    def hypernyms(self, synset: int) -> tuple[int, ...]:
        text = self._hyper[synset]
        return tuple(int(x) for x in text.split(",")) if text else ()

    def relation(self, a: str, b: str, *, senses: int = 0) -> str | None:
        """How ``a`` relates to ``b``: "synonym" (a shared synset), "hyponym" (a is a kind of
        b: a synset of a has a synset of b as direct hypernym), "hypernym" (the reverse),
        "antonym", or None (unrelated, siblings, or unknown)."""
        return _relation(self, a, b, senses)[0]

    def relation_pos(self, a: str, b: str, *, senses: int = 0) -> tuple[str | None, str]:
        """:meth:`relation` and the part of speech it holds in ("n", "v", "a", "r"; "" if none)."""
        return _relation(self, a, b, senses)

    def is_kind_of(self, word: str, kind: str, *, depth: int = 8) -> bool:
        """Whether a noun sense of ``word`` has the first noun sense of ``kind`` among its
        hypernyms ("bottle", "carton" and "jar" are kinds of "container")."""
        target = next((int(p[1:].split(",")[0]) for p in self._lemmas.get(kind, "").split() if p[0] == "n"), None)
        if target is None:
            return False
        frontier = {s for s in self.synsets(word) if self._pos[s] == "n"}
        seen = set(frontier)
        for _ in range(depth):
            if target in frontier:
                return True
            frontier = {h for s in frontier for h in self.hypernyms(s)} - seen
            seen |= frontier
        return target in frontier

    def first_verb_class(self, word: str) -> str | None:
        """The lexicographer class of ``word``'s most frequent verb sense ("change" for "dry",
        "contact" for "put", "motion" for "slide"), or None if WordNet has no verb ``word``."""
        for lemma, pos in self.lemmas(word):
            if pos != "v":
                continue
            first = next((int(p[1:].split(",")[0]) for p in self._lemmas[lemma].split() if p[0] == "v"), None)
            if first is not None and self._lex:
                name = LEXNAMES[int(self._lex[2 * first : 2 * first + 2], 36)]
                return name.split(".", 1)[1]
        return None

    def verb_synonyms(self, word: str) -> tuple[str, ...]:
        """The other lemmas of ``word``'s most frequent verb sense ("put", "set", "lay" for "place")."""
        first = next(
            (
                int(p[1:].split(",")[0])
                for lemma, pos in self.lemmas(word)
                if pos == "v"
                for p in self._lemmas[lemma].split()
                if p[0] == "v"
            ),
            None,
        )
        return () if first is None else tuple(x for x in self.members(first) if x != word)

    def names(self, word: str, senses: int = 2) -> frozenset[str]:
        """One-word lemmas that name ``word``'s thing in its first ``senses`` senses: its synonyms
        and its direct hypernyms' lemmas ("refrigerator" and "icebox" for "fridge")."""
        out: set[str] = set()
        for s in self.synsets(word, senses):
            for x in (s, *self.hypernyms(s)):
                out.update(w for w in self.members(x) if " " not in w and "-" not in w)
        out.discard(word)
        return frozenset(out)

    def members(self, synset: int) -> tuple[str, ...]:
        """The lemmas of ``synset`` (an index over every lemma, built on first use: about 0.1 s)."""
        with _LOCK:
            if self._members is None:
                members: dict[int, list[str]] = {}
                for lemma, entry in self._lemmas.items():
                    for part in entry.split():
                        for x in part[1:].split(","):
                            members.setdefault(int(x), []).append(lemma)
                self._members = {k: tuple(v) for k, v in members.items()}
            return self._members.get(synset, ())

    def is_verb(self, word: str) -> bool:
        return any(pos == "v" for _, pos in self.lemmas(word))


@lru_cache(maxsize=262144)
def _relation(wn: WordNet, a: str, b: str, senses: int) -> tuple[str | None, str]:
    sa, sb = wn.synsets(a, senses), wn.synsets(b, senses)
    if not sa or not sb:
        return None, ""
    shared = sa & sb
    if shared:
        return "synonym", wn.pos_of(min(shared))
    for s in sa:
        hit = next((int(x) for x in wn._anto.get(str(s), "").split(",") if x and int(x) in sb), None)
        if hit is not None:
            return "antonym", wn.pos_of(s)
    for s in sa:
        if any(h in sb for h in wn.hypernyms(s)):
            return "hyponym", wn.pos_of(s)
    for s in sb:
        if any(h in sa for h in wn.hypernyms(s)):
            return "hypernym", wn.pos_of(s)
    return None, ""


_LOADED: WordNet | None = None
_LOCK = threading.Lock()


def get_wordnet(path: Path | None = None) -> WordNet:
    """The process's WordNet (loaded once: about 0.3 s and 40 MB)."""
    global _LOADED
    with _LOCK:
        if path is not None:
            return WordNet(path)
        if _LOADED is None:
            _LOADED = WordNet(DATA)
        return _LOADED


# --------------------------------------------------------------------------- builder
def build(src: Path, out: Path) -> dict[str, Any]:
    """The lite database from the Princeton files in ``src`` (data.*, index.*, *.exc)."""
    ids, hyper, anto, lex = _read_data(src)
    lemmas = _read_index(src, ids)
    exc = _read_exceptions(src)
    payload = {
        "version": (
            "Princeton WordNet 3.0: lemmas, hypernyms (@, @i), antonyms (!), lexicographer files, exceptions; "
            "see WORDNET_LICENSE"
        ),
        "lex": "".join(_base36(n) for n in lex),
        "lemmas": {k: " ".join(v) for k, v in sorted(lemmas.items())},
        "hyper": [",".join(str(ids[t]) for t in ups) for ups in hyper],
        "anto": {str(k): ",".join(str(ids[t]) for t in v) for k, v in sorted(anto.items())},
        "exc": exc,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    with gzip.GzipFile(out, "wb", mtime=0) as fh:  # mtime 0: the same input builds the same bytes
        fh.write(json.dumps(payload, separators=(",", ":"), sort_keys=True).encode())
    return {"synsets": len(hyper), "lemmas": len(lemmas), "bytes": out.stat().st_size}


def _base36(n: int) -> str:
    digits = "0123456789abcdefghijklmnopqrstuvwxyz"
    return digits[n // 36] + digits[n % 36]


def _read_data(
    src: Path,
) -> tuple[dict[tuple[str, str], int], list[list[tuple[str, str]]], dict[int, list[tuple[str, str]]], list[int]]:
    """Synset ids by (pos, offset) in file order, each synset's hypernym and antonym targets,
    and its lexicographer file number."""
    ids: dict[tuple[str, str], int] = {}
    hyper: list[list[tuple[str, str]]] = []
    anto: dict[int, list[tuple[str, str]]] = {}
    lex: list[int] = []
    for pos, name in _POS.items():
        for line in (src / f"data.{name}").read_text(encoding="utf-8").splitlines():
            if line.startswith(" "):
                continue
            head = line.split(" | ")[0].split()
            key = (pos, head[0])
            ids[key] = len(hyper)
            lex.append(int(head[1]))
            ups, opp = _pointers(head)
            hyper.append(ups)
            if opp:
                anto[ids[key]] = opp
    return ids, hyper, anto, lex


def _pointers(head: list[str]) -> tuple[list[tuple[str, str]], list[tuple[str, str]]]:
    """A data line's hypernym (@, @i) and antonym (!) targets as (pos, offset)."""
    w = int(head[3], 16)
    k = 4 + 2 * w
    ups: list[tuple[str, str]] = []
    opp: list[tuple[str, str]] = []
    for _ in range(int(head[k])):
        sym, off, p = head[k + 1], head[k + 2], head[k + 3]
        target = ("a" if p in "as" else p, off)
        if sym in ("@", "@i"):
            ups.append(target)
        elif sym == "!":
            opp.append(target)
        k += 4
    return ups, opp


def _read_index(src: Path, ids: dict[tuple[str, str], int]) -> dict[str, list[str]]:
    """Each lemma's synset ids in sense order, one "<pos>id,id" entry per part of speech."""
    lemmas: dict[str, list[str]] = {}
    for pos, name in _POS.items():
        for line in (src / f"index.{name}").read_text(encoding="utf-8").splitlines():
            if line.startswith(" "):
                continue
            parts = line.split()
            lemma = parts[0].replace("_", " ")
            skip = int(parts[3])
            offsets = parts[4 + skip + 2 :]
            lemmas.setdefault(lemma, []).append(pos + ",".join(str(ids[(pos, o)]) for o in offsets))
    return lemmas


def _read_exceptions(src: Path) -> dict[str, dict[str, str]]:
    """Irregular inflections per part of speech: inflected form -> "base,base"."""
    exc: dict[str, dict[str, str]] = {}
    for pos, name in _POS.items():
        for line in (src / f"{name}.exc").read_text(encoding="utf-8").splitlines():
            word, *bases = line.split()
            exc.setdefault(pos, {})[word.replace("_", " ")] = ",".join(b.replace("_", " ") for b in bases)
    return exc


if __name__ == "__main__":  # pragma: no cover - a maintenance command
    if len(sys.argv) != 4 or sys.argv[1] != "build":
        raise SystemExit(__doc__)
    print(build(Path(sys.argv[2]), Path(sys.argv[3])))
