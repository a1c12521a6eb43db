"""Instruction tokenizer on the ``tokenizers`` library (importable without torch).

Two sources of tokenizers, one wrapper (:class:`InstructionTokenizer`):

* :func:`train_default_tokenizer` trains a small **byte-level BPE** on
  :func:`wire.instructions.all_texts` for the from-scratch presets (vocab 512). Byte-level
  means every string encodes (no ``<unk>`` ever) and decode(encode(t)) == t exactly. Digits are
  split one per token (``"35"`` → ``"3"``, ``"5"``), so any distance tokenizes the same way.
  No normaliser: case and punctuation are kept. Training is deterministic (the ``tokenizers``
  BPE trainer breaks count ties by pair id, and the corpus order is fixed); the tests check
  two trainings in different processes give the same ``tokenizer.json``.
  Special tokens of the default tokenizer: ``<pad>`` = 0, ``<unk>`` = 1, ``<s>`` (bos) = 2,
  ``</s>`` (eos) = 3.
* :meth:`InstructionTokenizer.load` reads any Hugging Face ``tokenizer.json`` (e.g.
  TinyLLaMA's SentencePiece-BPE conversion, where ``<unk>`` = 0, ``<s>`` = 1, ``</s>`` = 2 and
  there is no pad token).

``encode`` never adds special tokens unless asked (``add_bos`` / ``add_eos``), whatever
post-processor the file defines, and user text can never produce a special token: the string
``"</s>"`` in an instruction is encoded as ordinary text (``encode_special_tokens`` is switched
on), so a client cannot inject control tokens.
"""
from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any, Iterable, Sequence

from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

__all__ = [
    "InstructionTokenizer", "train_default_tokenizer", "default_tokenizer", "validate_text",
    "SPECIAL_TOKENS", "PAD_ID", "UNK_ID", "BOS_ID", "EOS_ID", "TOKENIZER_FILE",
]

TOKENIZER_FILE = "tokenizer.json"
SPECIAL_TOKENS = ("<pad>", "<unk>", "<s>", "</s>")   # ids 0, 1, 2, 3 in the default tokenizer
PAD_ID, UNK_ID, BOS_ID, EOS_ID = 0, 1, 2, 3

# Extra corpus lines so digits, units and a few plain words are always seen in training.
_EXTRA_TEXTS = (
    "0 1 2 3 4 5 6 7 8 9",
    "1 meter, 5 meters, 10 meters, 100 meters, 1000 meters.",
    "left right straight ahead lane road highway exit intersection light junction",
)

# Candidate spellings when a loaded file does not say which tokens are special.
_CANDIDATES = {
    "pad": ("<pad>", "[PAD]", "<|pad|>", "<|finetune_right_pad_id|>"),
    "unk": ("<unk>", "[UNK]", "<|unk|>"),
    "bos": ("<s>", "<|begin_of_text|>", "<bos>", "[CLS]", "<|startoftext|>"),
    "eos": ("</s>", "<|end_of_text|>", "<eos>", "<|endoftext|>", "[SEP]"),
}


def _resolve(tok: Tokenizer, explicit: str | None, role: str) -> int | None:
    names = (explicit,) if explicit is not None else _CANDIDATES[role]
    for name in names:
        idx = tok.token_to_id(name)
        if idx is not None:
            return idx
    if explicit is not None:
        raise ValueError(f"{role}_token: {explicit!r} is not in the vocabulary")
    return None


class InstructionTokenizer:
    """A thin wrapper over ``tokenizers.Tokenizer`` with the project's conventions.

    ``pad_id`` / ``unk_id`` / ``bos_id`` / ``eos_id`` are looked up by token string (explicit
    names, or common spellings); any may be None. Files without a pad token (LLaMA) get
    ``pad_id`` = ``unk_id`` (else ``eos_id``): padded positions are masked anyway.
    """

    def __init__(self, tokenizer: Tokenizer, *, pad_token: str | None = None,
                 unk_token: str | None = None, bos_token: str | None = None,
                 eos_token: str | None = None):
        if not isinstance(tokenizer, Tokenizer):
            raise TypeError("tokenizer: must be a tokenizers.Tokenizer")
        self._tok = tokenizer
        self._tok.encode_special_tokens = True      # user text never yields special tokens
        self.unk_id = _resolve(tokenizer, unk_token, "unk")
        self.bos_id = _resolve(tokenizer, bos_token, "bos")
        self.eos_id = _resolve(tokenizer, eos_token, "eos")
        pad = _resolve(tokenizer, pad_token, "pad")
        self.pad_id = pad if pad is not None else (
            self.unk_id if self.unk_id is not None else self.eos_id)

    # -- construction / persistence ------------------------------------------------------------
    @classmethod
    def from_str(cls, json_str: str, **special: str | None) -> InstructionTokenizer:
        try:
            tok = Tokenizer.from_str(json_str)
        except Exception as e:  # the Rust side raises a plain Exception
            raise ValueError(f"tokenizer: not a valid tokenizer.json ({e})") from None
        return cls(tok, **special)

    @classmethod
    def load(cls, path: str | os.PathLike, **special: str | None) -> InstructionTokenizer:
        """Load a ``tokenizer.json`` (a file, or a directory containing one)."""
        p = Path(path)
        if p.is_dir():
            p = p / TOKENIZER_FILE
        if not p.is_file():
            raise FileNotFoundError(f"tokenizer: no such file {str(p)!r}")
        return cls.from_str(p.read_text(encoding="utf-8"), **special)

    def to_str(self, pretty: bool = False) -> str:
        return self._tok.to_str(pretty=pretty)

    def save(self, path: str | os.PathLike) -> Path:
        """Write ``tokenizer.json``: to ``path`` if it ends in ``.json``, else into the
        directory ``path`` (created). Returns the file written."""
        p = Path(path)
        if p.suffix != ".json":
            p.mkdir(parents=True, exist_ok=True)
            p = p / TOKENIZER_FILE
        else:
            p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(self.to_str(pretty=True), encoding="utf-8")
        return p

    # -- vocabulary ----------------------------------------------------------------------------
    @property
    def max_token_chars(self) -> int:
        """The longest vocabulary entry, in characters (an upper bound of what one token
        covers: subword markers only make entries longer)."""
        n = self.__dict__.get("_max_token_chars")
        if n is None:
            n = self.__dict__["_max_token_chars"] = max(
                (len(t) for t in self._tok.get_vocab(with_added_tokens=True)), default=1)
        return n

    @property
    def vocab_size(self) -> int:
        return self._tok.get_vocab_size(with_added_tokens=True)

    def __len__(self) -> int:
        return self.vocab_size

    @property
    def backend(self) -> Tokenizer:
        """The wrapped ``tokenizers.Tokenizer``."""
        return self._tok

    def token_to_id(self, token: str) -> int | None:
        return self._tok.token_to_id(token)

    def id_to_token(self, idx: int) -> str | None:
        return self._tok.id_to_token(idx)

    # -- encode / decode -----------------------------------------------------------------------
    def _wrap(self, ids: list[int], add_bos: bool, add_eos: bool) -> list[int]:
        if add_bos:
            if self.bos_id is None:
                raise ValueError("add_bos: this tokenizer has no bos token")
            ids = [self.bos_id] + ids
        if add_eos:
            if self.eos_id is None:
                raise ValueError("add_eos: this tokenizer has no eos token")
            ids = ids + [self.eos_id]
        return ids

    def encode(self, text: str, add_bos: bool = False, add_eos: bool = False) -> list[int]:
        """Token ids of ``text``; no special tokens unless ``add_bos`` / ``add_eos``."""
        ids = self._tok.encode(text, add_special_tokens=False).ids
        return self._wrap(ids, add_bos, add_eos)

    def encode_batch(self, texts: Sequence[str], add_bos: bool = False,
                     add_eos: bool = False) -> list[list[int]]:
        encs = self._tok.encode_batch(list(texts), add_special_tokens=False)
        return [self._wrap(e.ids, add_bos, add_eos) for e in encs]

    def decode(self, ids: Iterable[int], skip_special_tokens: bool = True) -> str:
        return self._tok.decode([int(i) for i in ids], skip_special_tokens=skip_special_tokens)

    def validate_text(self, text: Any, field: str, max_tokens: int,
                      add_bos: bool = False) -> list[int]:
        """Check a client's text and return its ids (see the module function)."""
        if isinstance(max_tokens, bool) or not isinstance(max_tokens, int) or max_tokens < 1:
            raise ValueError(f"max_tokens: must be a positive integer, got {max_tokens!r}")
        # cheap length bound first: tokenising megabytes holds the GIL for seconds (an 8 MB
        # instruction took 15 s to be refused). No text of max_tokens tokens is longer than
        # this, whitespace between the tokens included (UTF-8: ≤ 4 bytes per character).
        limit = max_tokens * (self.max_token_chars + 8)
        n = len(text) if isinstance(text, (str, bytes, bytearray, memoryview)) else 0
        if isinstance(text, (bytes, bytearray, memoryview)) and n > 4 * limit or \
                isinstance(text, str) and n > limit:
            unit = "characters" if isinstance(text, str) else "bytes"
            raise ValueError(f"{field}: too long ({n} {unit}; {max_tokens} tokens are at most "
                             f"{limit} characters)")
        if isinstance(text, (bytes, bytearray, memoryview)):
            try:
                text = bytes(text).decode("utf-8")
            except UnicodeDecodeError:
                raise ValueError(f"{field}: not valid UTF-8") from None
        elif isinstance(text, str):
            try:
                text.encode("utf-8")          # lone surrogates are not valid text
            except UnicodeEncodeError:
                raise ValueError(f"{field}: not valid UTF-8") from None
        else:
            raise ValueError(f"{field}: must be a string, got {type(text).__name__}")
        if not text.strip():
            raise ValueError(f"{field}: must not be empty")
        ids = self.encode(text)
        if len(ids) > max_tokens:
            raise ValueError(f"{field}: too long ({len(ids)} tokens > max {max_tokens})")
        return self._wrap(ids, add_bos, False)

    def __repr__(self) -> str:
        return (f"InstructionTokenizer(vocab_size={self.vocab_size}, pad_id={self.pad_id}, "
                f"unk_id={self.unk_id}, bos_id={self.bos_id}, eos_id={self.eos_id})")


def _corpus() -> list[str]:
    from wire.instructions import all_texts
    return all_texts() + list(_EXTRA_TEXTS)


def train_default_tokenizer(vocab_size: int = 512,
                            texts: Iterable[str] | None = None) -> InstructionTokenizer:
    """Train the byte-level BPE instruction tokenizer (deterministic; vocab ≤ ``vocab_size``).

    ``texts`` defaults to every rendered instruction paraphrase plus a few digit/unit lines.
    """
    n_base = len(SPECIAL_TOKENS) + len(pre_tokenizers.ByteLevel.alphabet())   # 4 + 256
    if isinstance(vocab_size, bool) or not isinstance(vocab_size, int) or vocab_size < n_base:
        raise ValueError(f"vocab_size: must be an integer >= {n_base} (specials + 256 bytes), "
                         f"got {vocab_size!r}")
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Digits(individual_digits=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=True),
    ])
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size, min_frequency=2, show_progress=False,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(list(texts) if texts is not None else _corpus(), trainer=trainer)
    out = InstructionTokenizer(tok, pad_token="<pad>", unk_token="<unk>", bos_token="<s>",
                               eos_token="</s>")
    assert (out.pad_id, out.unk_id, out.bos_id, out.eos_id) == (PAD_ID, UNK_ID, BOS_ID, EOS_ID)
    return out


@functools.lru_cache(maxsize=4)
def default_tokenizer(vocab_size: int = 512) -> InstructionTokenizer:
    """A shared, lazily trained default tokenizer (treat as read-only)."""
    return train_default_tokenizer(vocab_size)


def validate_text(text: Any, field: str, max_tokens: int,
                  tokenizer: InstructionTokenizer | None = None) -> list[int]:
    """Validate a client's text and return its token ids (no special tokens).

    Raises ValueError ``"{field}: ..."`` for non-text input (``bytes`` are decoded as UTF-8:
    ``"{field}: not valid UTF-8"``), empty or whitespace-only text
    (``"{field}: must not be empty"``), or more than ``max_tokens`` tokens
    (``"{field}: too long (N tokens > max M)"``). Uses :func:`default_tokenizer` when
    ``tokenizer`` is None.
    """
    tok = tokenizer if tokenizer is not None else default_tokenizer()
    return tok.validate_text(text, field, max_tokens)
