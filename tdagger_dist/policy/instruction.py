"""Offline instruction embeddings: a deterministic stand-in for a VLM text encoder.

A π0.5/SmolVLA-style policy reads its instruction through a pretrained vision-language model. This project runs
offline with state observations, so the instruction is embedded without any model hub or download:

1. lower-case the text and split it into word tokens (``[a-z0-9]+``);
2. count word n-grams of orders ``NGRAM_ORDERS`` = 1, 2, 3 (``"red"``, ``"red cube"``, ``"the red cube"``), each
   hashed into one of ``N_BUCKETS`` buckets with ``zlib.crc32`` (stable across processes and platforms, unlike
   Python's salted ``hash``). Trigrams are there because uni+bi-grams alone cannot tell "the red cube ... on the
   green cube" from "the green cube ... on the red cube": both strings have the same multiset of bigrams;
3. project the bucket counts (N_BUCKETS,) with a fixed Gaussian matrix (N_BUCKETS, dim) drawn from
   ``numpy.random.default_rng(seed)`` (PCG64: the same numbers on every machine);
4. L2-normalise.

What it is *not*: a semantic encoder. Two instructions are close only as far as they share words and word pairs;
synonyms are unrelated and hash collisions between grams are possible (rare at 4096 buckets for short strings).
Within one task family the instruction is constant, so the policy uses it as a task identifier.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

N_BUCKETS = 4096
NGRAM_ORDERS = (1, 2, 3)
DEFAULT_DIM = 64
DEFAULT_SEED = 0
_WORD = re.compile(r"[a-z0-9]+")


def tokenize(text: str) -> list[str]:
    """Lower-cased word tokens of ``text`` (letters and digits; punctuation separates words)."""
    if not isinstance(text, str):
        raise TypeError(f"instruction must be a str, got {type(text).__name__}: {text!r}")
    return _WORD.findall(text.lower())


def _grams(words: list[str]) -> list[str]:
    return [" ".join(words[i : i + n]) for n in NGRAM_ORDERS for i in range(len(words) - n + 1)]


@lru_cache(maxsize=8)
def _projection(dim: int, seed: int) -> NDArray[np.float64]:
    # (N_BUCKETS, dim) fixed Gaussian; 1/sqrt(dim) keeps entries O(1) before the final normalisation.
    return np.random.default_rng(seed).standard_normal((N_BUCKETS, dim)) / np.sqrt(dim)


def embed_instruction(text: str, dim: int = DEFAULT_DIM, *, seed: int = DEFAULT_SEED) -> NDArray[np.float32]:
    """Embed one instruction as a unit vector (dim,) float32; identical for identical (text, dim, seed)."""
    if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
        raise ValueError(f"dim={dim!r} must be an integer >= 1")
    words = tokenize(text)
    if not words:
        raise ValueError(f"instruction {text!r} has no word tokens to embed")
    counts = np.zeros(N_BUCKETS, dtype=np.float64)  # (N_BUCKETS,) hashed bag of n-grams
    for gram in _grams(words):
        counts[zlib.crc32(gram.encode("utf-8")) % N_BUCKETS] += 1.0
    vec = counts @ _projection(dim, seed)  # (dim,)
    norm = float(np.linalg.norm(vec))
    if norm == 0.0:  # not reachable with a Gaussian projection, kept as a guard against silent NaNs
        raise ValueError(f"instruction {text!r} embedded to the zero vector")
    return (vec / norm).astype(np.float32)


def embed_instructions(
    texts: Sequence[str], dim: int = DEFAULT_DIM, *, seed: int = DEFAULT_SEED
) -> NDArray[np.float32]:
    """Embed several instructions -> (N, dim) float32, one unit row each."""
    if isinstance(texts, str):
        raise TypeError("texts must be a sequence of strings, not one string: use embed_instruction")
    if len(texts) == 0:
        return np.zeros((0, dim), dtype=np.float32)
    return np.stack([embed_instruction(t, dim, seed=seed) for t in texts])
