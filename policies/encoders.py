"""Language and visual token encoders shared by the policies.

- `WordTokenizer`: word-level ids over a fixed task vocabulary (<pad> = 0, <unk> = 1).
- `LanguageEncoder`: ids (B, L) -> language features (B, L, d_l).
- `ObjectTokenizer`: per-object feature vectors from the simulator -> visual tokens (d).
- `ImageTokenizer`: RGB frames (B, 3, S, S) -> a grid of visual tokens (optional path).
- `MaskedAttention`: multi-head attention with a key padding mask, used by these encoders and by
  BICPO-VLA.

Object tokens: `PolicyBatch.visual[b, t, i]` is one object's float vector of d_v entries, laid out
by the simulator (`bicpo_wbc.sim.observations.TOKEN_LAYOUT`, d_v = 24: position, 6D rotation,
size, one-hot color, one-hot category; zero rows with visual_mask False pad the scene). The
encoder needs only d_v: an MLP reads the whole vector, so its first layer acts on the one-hot
blocks as a color and category embedding.
"""

from __future__ import annotations

import json
import math
import re
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from policies.errors import PolicyError

PAD_ID, UNK_ID = 0, 1

_WORD = re.compile(r"[a-z]+")


class EncoderError(PolicyError, ValueError):
    """Bad input to an encoder: shapes, vocabularies, token ids out of range."""


class WordTokenizer:
    """Word-level tokenizer over a fixed vocabulary.

    Text is lowercased and split on non-letters; words outside the vocabulary map to <unk>.

    Args:
        vocabulary: the words, in id order after <pad> (0) and <unk> (1); duplicates and case are
            folded.
    """

    def __init__(self, vocabulary: Sequence[str]):
        words: list[str] = []
        for word in vocabulary:
            if not isinstance(word, str) or _WORD.fullmatch(word.lower()) is None:
                raise EncoderError(f"vocabulary entry {word!r} is not a single word of letters")
            if word.lower() not in words:
                words.append(word.lower())
        self.words = tuple(words)
        self._ids = {w: i + 2 for i, w in enumerate(self.words)}

    @classmethod
    def from_texts(cls, texts: Sequence[str]) -> "WordTokenizer":
        """A tokenizer whose vocabulary is every word of `texts`, in order of first use."""
        return cls([w for text in texts for w in cls.split(text)])

    @staticmethod
    def split(text: str) -> list[str]:
        """Lowercased words of `text` (runs of letters)."""
        return _WORD.findall(text.lower())

    @property
    def vocab_size(self) -> int:
        """Number of ids, <pad> and <unk> included."""
        return len(self.words) + 2

    def encode(self, texts: Sequence[str], length: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Ids (B, L) int64 and mask (B, L) bool (True on real tokens), right-padded with <pad>.

        L is the longest text's word count, or `length` (longer texts are an error).
        """
        rows = [[self._ids.get(w, UNK_ID) for w in self.split(text)] for text in texts]
        longest = max((len(r) for r in rows), default=0)
        length = longest if length is None else length
        if longest > length:
            raise EncoderError(f"a text has {longest} words, more than length={length}")
        ids = torch.full((len(rows), length), PAD_ID, dtype=torch.int64)
        for i, row in enumerate(rows):
            ids[i, : len(row)] = torch.tensor(row, dtype=torch.int64)
        return ids, ids != PAD_ID

    def to_json(self) -> str:
        return json.dumps({"words": list(self.words)})

    @classmethod
    def from_json(cls, text: str) -> "WordTokenizer":
        try:
            words = json.loads(text)["words"]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise EncoderError(f"not a WordTokenizer JSON ({exc}): {text[:80]!r}") from exc
        return cls(words)


def sinusoidal(positions: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features (..., dim) of real-valued positions (...), dim even."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=positions.device) / half)
    angles = positions[..., None].float() * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of x (..., N, d) over the N axis where mask (..., N) is True; 0 where none is."""
    weights = mask.unsqueeze(-1).to(x.dtype)
    return (x * weights).sum(-2) / weights.sum(-2).clamp_min(1.0)


class MaskedAttention(nn.Module):
    """Multi-head attention of queries (B, Q, d) over keys/values (B, K, d_kv).

    `key_mask` (B, K) bool is True on real keys. A row without any real key attends to nothing:
    its output is zero (never NaN).
    """

    def __init__(self, d_model: int, n_heads: int, d_kv: int | None = None):
        super().__init__()
        if d_model % n_heads:
            raise EncoderError(f"d_model={d_model} is not divisible by n_heads={n_heads}")
        d_kv = d_model if d_kv is None else d_kv
        self.n_heads = n_heads
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_kv, 2 * d_model)
        self.out = nn.Linear(d_model, d_model)

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        """(B, S, d) -> (B, heads, S, d / heads)."""
        return x.view(x.shape[0], x.shape[1], self.n_heads, -1).transpose(1, 2)

    def keys_values(self, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Projected keys and values (B, heads, K, d / heads) of keys (B, K, d_kv), for `attend`
        (computed once where the same keys serve several queries)."""
        k, v = self.kv(keys).chunk(2, dim=-1)
        return self._split(k), self._split(v)

    def logits(self, query: torch.Tensor, keys: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        """Attention logits (B, heads, Q, K) of the same queries and keys, -inf on masked keys."""
        q, (k, _) = self._split(self.q(query)), self.keys_values(keys)
        scores = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])
        return scores.masked_fill(~key_mask[:, None, None, :], float("-inf"))

    def forward(self, query: torch.Tensor, keys: torch.Tensor, key_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.attend(query, self.keys_values(keys), key_mask)

    def attend(
        self, query: torch.Tensor, keys_values: tuple[torch.Tensor, torch.Tensor], key_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Attention of query (B, Q, d) over projected keys and values (`keys_values`)."""
        b, nq, d = query.shape
        q, (k, v) = self._split(self.q(query)), keys_values
        if key_mask is None:
            y = F.scaled_dot_product_attention(q, k, v)
        else:
            empty = ~key_mask.any(-1)
            mask = key_mask | empty[:, None]  # let empty rows attend somewhere, then zero them
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])
            y = y.masked_fill(empty[:, None, None, None], 0.0)
        return self.out(y.transpose(1, 2).reshape(b, nq, d))


class LanguageEncoder(nn.Module):
    """Instruction ids (B, L) -> language features L (B, L, d_l).

    A word embedding with sinusoidal positions and one pre-norm self-attention block over the real
    tokens (`mask` (B, L) bool).
    """

    def __init__(self, vocab_size: int, d_l: int, n_heads: int):
        super().__init__()
        self.vocab_size = vocab_size
        self.embed = nn.Embedding(vocab_size, d_l)
        self.norm1 = nn.LayerNorm(d_l)
        self.attn = MaskedAttention(d_l, n_heads)
        self.norm2 = nn.LayerNorm(d_l)
        self.mlp = nn.Sequential(nn.Linear(d_l, 4 * d_l), nn.GELU(), nn.Linear(4 * d_l, d_l))

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.vocab_size):
            raise EncoderError(f"token ids span [{int(ids.min())}, {int(ids.max())}], vocab_size={self.vocab_size}")
        x = self.embed(ids) + sinusoidal(torch.arange(ids.shape[1], device=ids.device), self.embed.embedding_dim)
        h = self.norm1(x)
        x = x + self.attn(h, h, mask)
        return x + self.mlp(self.norm2(x))


class ObjectTokenizer(nn.Module):
    """Per-object features (..., N_v, d_v) -> visual tokens (..., N_v, d): an MLP per object."""

    def __init__(self, d_v: int, d_model: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(d_v, d_model), nn.GELU(), nn.Linear(d_model, d_model))

    def forward(self, objects: torch.Tensor) -> torch.Tensor:
        return self.mlp(objects)


class ImageTokenizer(nn.Module):
    """RGB frames (B, 3, S, S) in [0, 1] -> visual tokens (B, grid^2, d).

    Three stride-2 convolutions, average-pooled to a grid x grid map, one token per cell with a
    learned position embedding. S must be a multiple of 8 (64 by default).
    """

    def __init__(self, d_model: int, image_size: int = 64, grid: int = 4):
        super().__init__()
        if image_size % 8 or image_size // 8 < grid:
            raise EncoderError(f"image_size={image_size} must be a multiple of 8 and at least 8 * grid={8 * grid}")
        self.image_size = image_size
        self.cnn = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2),
            nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1),
            nn.GELU(),
            nn.Conv2d(64, d_model, 3, stride=2, padding=1),
            nn.AdaptiveAvgPool2d(grid),
        )
        self.position = nn.Parameter(0.02 * torch.randn(grid * grid, d_model))

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        if frames.shape[-3:] != (3, self.image_size, self.image_size):
            s = self.image_size
            raise EncoderError(f"frames have shape {tuple(frames.shape)}, expected (B, 3, {s}, {s})")
        x = self.cnn(frames * 2.0 - 1.0)  # (B, d, grid, grid)
        return x.flatten(2).transpose(1, 2) + self.position
