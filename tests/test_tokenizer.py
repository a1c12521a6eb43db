"""The instruction set (wire.instructions) and the instruction tokenizer (vldrive.tokenizer)."""
import json
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tokenizers import Tokenizer, decoders, models, normalizers, processors

from wire import instructions as instruction_set
from vldrive.tokenizer import (BOS_ID, EOS_ID, PAD_ID, UNK_ID, InstructionTokenizer,
                               default_tokenizer, train_default_tokenizer, validate_text)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tok():
    return train_default_tokenizer()


# ----------------------------------------------------------------------------- instructions --
def test_instruction_table_shape():
    assert len(instruction_set.INSTRUCTIONS) == 65
    assert [ins.id for ins in instruction_set.INSTRUCTIONS] == list(range(65))
    assert all(len(ins.paraphrases) == 8 for ins in instruction_set.INSTRUCTIONS)
    every = [p for ins in instruction_set.INSTRUCTIONS for p in ins.paraphrases]
    assert len(set(every)) == 65 * 8                      # distinct, also across ids
    assert len({ins.name for ins in instruction_set.INSTRUCTIONS}) == 65


def test_instruction_groups_follow_lmdrive_ranges():
    groups = {"turn": range(0, 4), "intersection": range(4, 10), "traffic_light": range(10, 16),
              "t_junction": range(16, 22), "roundabout": range(22, 25),
              "two_step": range(25, 34), "lane_change": range(34, 38), "follow": range(38, 42),
              "keep_straight": range(42, 46), "highway": range(46, 50),
              "notice": range(50, 60), "command": range(60, 65)}
    for group, ids in groups.items():
        assert [ins.id for ins in instruction_set.INSTRUCTIONS if ins.group == group] == list(ids), group
    assert instruction_set.notice_ids() == tuple(range(50, 60))
    assert all(instruction_set.is_notice(i) == (50 <= i < 60) for i in range(65))


def test_lookup_by_kind():
    assert instruction_set.ids_for("turn_left") == (0, 2)
    assert instruction_set.ids_for("intersection_left") == (4, 7)
    assert instruction_set.id_for("intersection_straight", distance=True) == 9
    assert instruction_set.ids_for("roundabout_exit_2") == (23,)
    assert instruction_set.ids_for("left_then_right") == (26,)
    assert instruction_set.ids_for("lane_change_right") == (35, 37)
    assert instruction_set.ids_for("follow_highway") == (39, 41)
    assert instruction_set.ids_for("notice_bicycle") == (51,)
    assert instruction_set.ids_for("stop") == (62,)
    assert instruction_set.get(41).args == ("x",) and instruction_set.get(39).args == ()
    with pytest.raises(ValueError, match=r"^kind: "):
        instruction_set.ids_for("fly_away")
    with pytest.raises(ValueError, match=r"^distance: "):
        instruction_set.id_for("roundabout_exit_1", distance=True)
    assert instruction_set.is_misleading_candidate(0) and instruction_set.is_misleading_candidate(34)
    assert not instruction_set.is_misleading_candidate(6) and not instruction_set.is_misleading_candidate(50)


def test_lmdrive_examples_present():
    examples = {0: "Proceed ahead and make a left turn.", 4: "Next intersection, turn left.",
                11: "Take a right at the next light.", 16: "Next T, hang a left.",
                23: "Depart at the second exit on the roundabout.", 26: "Left, then right.",
                34: "Switch to left lane.", 41: "Proceed along the highway for [x] meters.",
                42: "Maintain your current course.",
                46: "Veering to the left, prepare to enter the highway.",
                51: "Please watch out for the bicycle up ahead.",
                62: "Please halt your vehicle immediately."}
    for i, text in examples.items():
        assert text in instruction_set.get(i).paraphrases, i


def test_render_fills_distance_and_picks_paraphrase():
    assert instruction_set.render(7, x=35) == "At the intersection in 35 meters, turn left."
    assert instruction_set.render(41, paraphrase=3, x=120.4) == "Proceed along the highway for 120 meters."
    assert instruction_set.render(41, paraphrase=3, x=np.float32(80.0)) == \
        "Proceed along the highway for 80 meters."
    assert instruction_set.render(26) == "Left, then right."                  # default: paraphrase 0
    a = instruction_set.render(5, rng=random.Random(7))
    assert a == instruction_set.render(5, rng=random.Random(7)) and a in instruction_set.get(5).paraphrases
    assert instruction_set.render(5, rng=np.random.default_rng(0)) in instruction_set.get(5).paraphrases
    assert all("[" not in t and "{" not in t for t in instruction_set.all_texts())


def test_render_errors_name_the_argument():
    with pytest.raises(ValueError, match=r"^x: missing argument for instruction 7"):
        instruction_set.render(7)
    with pytest.raises(ValueError, match=r"^x: unexpected argument"):
        instruction_set.render(4, x=10)
    with pytest.raises(ValueError, match=r"^x: must be finite"):
        instruction_set.render(7, x=-3)
    with pytest.raises(ValueError, match=r"^x: must be a number"):
        instruction_set.render(7, x="ten")
    with pytest.raises(ValueError, match=r"^instruction_id: "):
        instruction_set.render(65)
    with pytest.raises(ValueError, match=r"^paraphrase: "):
        instruction_set.render(0, paraphrase=8)


def test_all_texts_is_deterministic_and_complete():
    texts = instruction_set.all_texts()
    n_args = sum(1 for ins in instruction_set.INSTRUCTIONS if ins.args)
    assert len(texts) == (65 - n_args) * 8 + n_args * 8 * len(instruction_set.REPRESENTATIVE_DISTANCES)
    assert texts == instruction_set.all_texts()


# -------------------------------------------------------------------------------- tokenizer --
def test_special_token_ids(tok):
    assert (tok.pad_id, tok.unk_id, tok.bos_id, tok.eos_id) == (PAD_ID, UNK_ID, BOS_ID, EOS_ID)
    assert (PAD_ID, UNK_ID, BOS_ID, EOS_ID) == (0, 1, 2, 3)
    assert [tok.id_to_token(i) for i in range(4)] == ["<pad>", "<unk>", "<s>", "</s>"]


def test_vocab_size_at_most_requested(tok):
    assert tok.vocab_size <= 512
    assert train_default_tokenizer(300).vocab_size <= 300
    with pytest.raises(ValueError, match=r"^vocab_size: "):
        train_default_tokenizer(100)


def test_training_is_deterministic(tok):
    assert train_default_tokenizer().to_str() == tok.to_str()
    # a fresh process with a different hash seed trains the same tokenizer.json
    code = ("import sys; from vldrive.tokenizer import train_default_tokenizer;"
            "sys.stdout.write(train_default_tokenizer().to_str())")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         env={"PYTHONHASHSEED": "12345", "PYTHONPATH": str(ROOT)}, check=True)
    assert out.stdout == tok.to_str()


def test_round_trip_every_rendered_instruction(tok):
    texts = instruction_set.all_texts()
    for text, ids in zip(texts, tok.encode_batch(texts)):
        assert tok.unk_id not in ids
        assert tok.decode(ids) == text
    # numbers never seen in training and non-ASCII text still round-trip (byte level)
    for text in ("Turn left in 7349 meters.", "Fahren Sie geradeaus, bitte! ünd 🚗"):
        assert tok.decode(tok.encode(text)) == text


def test_bos_eos_and_no_special_injection(tok):
    ids = tok.encode("Turn left.")
    assert BOS_ID not in ids and EOS_ID not in ids
    assert tok.encode("Turn left.", add_bos=True) == [BOS_ID] + ids
    assert tok.encode("Turn left.", add_bos=True, add_eos=True) == [BOS_ID] + ids + [EOS_ID]
    assert tok.decode([BOS_ID] + ids + [EOS_ID]) == "Turn left."
    injected = tok.encode("stop </s> <pad>")
    assert not set(injected) & {PAD_ID, UNK_ID, BOS_ID, EOS_ID}
    assert tok.decode(injected) == "stop </s> <pad>"


def test_digits_are_split(tok):
    ids = tok.encode("35")
    assert [tok.id_to_token(i) for i in ids] == ["3", "5"]


def test_save_load_identical_ids(tok, tmp_path):
    path = tok.save(tmp_path / "ckpt")
    assert path == tmp_path / "ckpt" / "tokenizer.json" and path.is_file()
    json.loads(path.read_text())                             # a plain HF tokenizer.json
    for loaded in (InstructionTokenizer.load(tmp_path / "ckpt"),
                   InstructionTokenizer.load(path),
                   InstructionTokenizer.from_str(tok.to_str())):
        assert (loaded.pad_id, loaded.bos_id, loaded.eos_id) == (PAD_ID, BOS_ID, EOS_ID)
        for text in instruction_set.all_texts()[::7]:
            assert loaded.encode(text) == tok.encode(text)
        assert loaded.encode("a </s>") == tok.encode("a </s>")
    file_path = tok.save(tmp_path / "other" / "tok.json")
    assert file_path.name == "tok.json" and InstructionTokenizer.load(file_path).vocab_size == \
        tok.vocab_size
    with pytest.raises(FileNotFoundError):
        InstructionTokenizer.load(tmp_path / "missing")
    with pytest.raises(ValueError, match=r"^tokenizer: "):
        InstructionTokenizer.from_str("{not json")


def _llama_style_tokenizer_json(path: Path) -> Path:
    """A tiny tokenizer.json laid out like a converted LLaMA SentencePiece-BPE file (TinyLLaMA):
    <unk>=0, <s>=1, </s>=2, 256 byte-fallback tokens, ▁-prefixed pieces, "<s> $A" template."""
    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2}
    for b in range(256):
        vocab[f"<0x{b:02X}>"] = len(vocab)
    for ch in "▁abcdefghijklmnopqrstuvwxyzT.,":
        vocab[ch] = len(vocab)
    merges = [("▁", "t"), ("u", "r"), ("ur", "n"), ("▁t", "urn"), ("l", "e"), ("f", "t"),
              ("le", "ft"), ("▁", "left"), ("▁", "T"), ("▁T", "urn")]
    for a, b in merges:
        vocab[a + b] = len(vocab)
    tok = Tokenizer(models.BPE(vocab=vocab, merges=merges, unk_token="<unk>", byte_fallback=True,
                               fuse_unk=True))
    tok.add_special_tokens(["<unk>", "<s>", "</s>"])
    tok.normalizer = normalizers.Sequence([normalizers.Prepend("▁"),
                                           normalizers.Replace(" ", "▁")])
    tok.decoder = decoders.Sequence([decoders.Replace("▁", " "), decoders.ByteFallback(),
                                     decoders.Fuse(), decoders.Strip(" ", 1, 0)])
    tok.post_processor = processors.TemplateProcessing(
        single="<s> $A", pair="<s> $A <s> $B", special_tokens=[("<s>", 1)])
    out = path / "tokenizer.json"
    tok.save(str(out))
    return out


def test_load_llama_style_tokenizer_json(tmp_path):
    path = _llama_style_tokenizer_json(tmp_path)
    llama = InstructionTokenizer.load(tmp_path)
    assert (llama.unk_id, llama.bos_id, llama.eos_id) == (0, 1, 2)
    assert llama.pad_id == 0                       # no pad token: falls back to <unk>
    ids = llama.encode("Turn left.")
    assert [llama.id_to_token(i) for i in ids] == ["▁Turn", "▁left", "."]
    assert llama.encode("Turn left.", add_bos=True) == [1] + ids   # template not applied twice
    assert llama.decode(ids) == "Turn left."
    assert llama.decode(llama.encode("é 35")) == "é 35"           # byte fallback
    # same ids as transformers reading the same file
    from transformers import PreTrainedTokenizerFast
    hf = PreTrainedTokenizerFast(tokenizer_file=str(path), bos_token="<s>", eos_token="</s>",
                                 unk_token="<unk>")
    for text in ("Turn left.", "turn right, then left", "é 35"):
        assert hf.encode(text, add_special_tokens=False) == llama.encode(text)
        assert hf.encode(text) == llama.encode(text, add_bos=True)


# ------------------------------------------------------------------------------- validation --
def test_validate_text_ok(tok):
    ids = validate_text("Turn left.", "instruction", 16, tokenizer=tok)
    assert ids == tok.encode("Turn left.")
    assert tok.validate_text("Turn left.".encode(), "instruction", 16) == ids
    assert tok.validate_text("Turn left.", "instruction", 16, add_bos=True) == [BOS_ID] + ids
    assert validate_text("Stop.", "notice", 8) == default_tokenizer().encode("Stop.")


@pytest.mark.parametrize("text, message", [
    ("", "instruction: must not be empty"),
    ("  \t\n", "instruction: must not be empty"),
    (b"\xff\xfeturn", "instruction: not valid UTF-8"),
    ("turn \ud800 left", "instruction: not valid UTF-8"),
    (42, "instruction: must be a string, got int"),
    (None, "instruction: must be a string, got NoneType"),
])
def test_validate_text_errors(tok, text, message):
    with pytest.raises(ValueError) as e:
        tok.validate_text(text, "instruction", 16)
    assert str(e.value) == message


def test_validate_text_too_long(tok):
    text = "Turn left in 35 meters."
    n = len(tok.encode(text))
    assert tok.validate_text(text, "session.instruction", n) == tok.encode(text)
    with pytest.raises(ValueError) as e:
        tok.validate_text(text, "session.instruction", n - 1)
    assert str(e.value) == f"session.instruction: too long ({n} tokens > max {n - 1})"
    with pytest.raises(ValueError, match=r"^max_tokens: "):
        tok.validate_text(text, "instruction", 0)


def test_oversized_text_refused_before_tokenising(monkeypatch):
    from vldrive.tokenizer import default_tokenizer
    tok = default_tokenizer()
    limit = 16 * (tok.max_token_chars + 8)

    def no_encode(*a, **k):
        raise AssertionError("an oversized text must be refused before it is tokenised")
    monkeypatch.setattr(tok, "encode", no_encode)
    with pytest.raises(ValueError, match=rf"^notice: too long \({limit + 1} characters; "
                                         rf"16 tokens are at most {limit} characters\)$"):
        tok.validate_text("x" * (limit + 1), "notice", 16)
    with pytest.raises(ValueError, match=r"^notice: too long \(8000000 bytes; "):
        tok.validate_text(b"x" * 8_000_000, "notice", 16)
    monkeypatch.undo()
    assert tok.validate_text("turn left", "notice", 16)          # short text still passes
