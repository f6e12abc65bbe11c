"""The instruction router: which expert does this instruction name? Exact, then embedding, then abstain.

``InstructionRouter.from_instructions(catalog).route(text)`` is the whole interface; see
:mod:`manager.router.core` for how it decides. The modules:

- :mod:`~manager.router.core`: :class:`InstructionRouter` (exact, embedding, word check);
- :mod:`~manager.router.alignment`: the default word check (query/candidate word alignment);
- :mod:`~manager.router.units`: the word units it compares (tokenisation, compounds, spelling);
- :mod:`~manager.router.evidence`: whether two words name the same thing (WordNet, phrasal verbs, kinds);
- :mod:`~manager.router.bags`: word-bag helpers that need no catalog (contrasts, rewrites, placement);
- :mod:`~manager.router.english`: closed-class English (function words, prepositions, numbers);
- :mod:`~manager.router.wordnet`: WordNet 3.0 relations (synonyms, hypernyms, antonyms), shipped;
- :mod:`~manager.router.encoder`: sentence encoders (packaged all-MiniLM-L6-v2, offline);
- :mod:`~manager.router.embeddings`: :class:`EmbeddingStore`, catalog embeddings on disk;
- :mod:`~manager.router.lexicon`: LIBERO's word lists, the optional check (:class:`Lexicon`);
- :mod:`~manager.router.analyzer`: the lexicon check's bags, goal clauses, spelling correction;
- :mod:`~manager.router.result`: :class:`RouteResult`.
"""

from __future__ import annotations

from manager.router.core import InstructionRouter
from manager.router.embeddings import EmbeddingStore
from manager.router.encoder import DEFAULT_MODEL, Encoder, SentenceEncoder, get_encoder, resolve_model_path
from manager.router.lexicon import CRITICAL_WORDS, PHRASES, STOPWORDS, SYNONYMS, WEAK_WORDS, Lexicon
from manager.router.result import RouteResult

__all__ = [
    "CRITICAL_WORDS",
    "DEFAULT_MODEL",
    "PHRASES",
    "STOPWORDS",
    "SYNONYMS",
    "WEAK_WORDS",
    "EmbeddingStore",
    "Encoder",
    "InstructionRouter",
    "Lexicon",
    "RouteResult",
    "SentenceEncoder",
    "get_encoder",
    "resolve_model_path",
]
