"""scripts/make-model.sh's default recipe end to end on a tiny model: make model's chain
(scripts/make-candidate.sh) runs every stage of issue 14's chain for real (the simulator's
expert, `vldrive collect --policy-checkpoint` with the chain's own models driving,
`apps.data.merge`, `vldrive train`) from a frozen-encoder directory, the final stage trains from
the kept encoder on the expert's and every round's routes, the checkpoint lands in MODEL_OUT
beside the model card already there, and a second run resumes to nothing.
The shapes are cut down (one short route per round, a few steps) through the script's own
knobs, so what is tested is the chain's wiring, not its recipe's quality."""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from vldrive.checkpoint import ENCODER_FILE, save_encoder
from vldrive.config import VLDriveConfig
from vldrive.model import VLDrive
from vldrive.tokenizer import default_tokenizer

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "make-model.sh"
SCENARIO = "intersection-straight"
ROUTE_M = "30"


def _routes(data: Path) -> list[str]:
    return [line.split()[0] for line in (data / "dataset_index.txt").read_text().splitlines()]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_chain_runs_every_stage_trains_on_its_dagger_routes_and_resumes(tmp_path):
    torch.manual_seed(0)
    src = tmp_path / "src"                       # stands in for checkpoints/vldrive-mini-encoder
    save_encoder(VLDrive(VLDriveConfig.from_name("vldrive-tiny")).eval(), src,
                 default_tokenizer())
    data = tmp_path / "expert" / "data"
    subprocess.run([sys.executable, "-m", "apps.cli", "collect", "--out", str(data),
                    "--scenarios", SCENARIO, "--routes", "2", "--seed", "0", "--route-m",
                    ROUTE_M, "--preset", "vldrive-tiny", "--workers", "1", "--quiet"],
                   cwd=ROOT, check=True, capture_output=True, timeout=300)
    work, out = tmp_path / "expert" / "chain", tmp_path / "expert" / "final"
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "MODEL_CARD.md").write_text("card\n")
    env = dict(os.environ, PY=sys.executable, MODEL_WORK=str(tmp_path / "expert"),
               MODEL_OUT=str(ckpt), MODEL_STAGES="chain", ENCODER=str(src), ROUNDS="2", ROUTES="1", PARTS=f"straight:{SCENARIO}",
               COLLECT_ARGS=f"--route-m {ROUTE_M}", LM0_STEPS="2", ROUND_STEPS="2",
               FINAL_STEPS="3", SEED="1",
               TRAIN_ARGS="--batch 2 --val-items 2 --workers 1 --threads 1")

    def run():
        r = subprocess.run(["bash", str(SCRIPT)], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
        return r.stdout + r.stderr

    log = run()
    stages = [line.split()[1] for line in log.splitlines()
              if line.startswith("[make-candidate]")]
    assert stages == ["data", "enc", "lm0", "round1", "round2", "final"]
    assert "[make-model] chain done" in log and "[make-model] collect" not in log

    # the rounds: round 1's driver is lm0 and it is fine-tuned (the next driver); the last
    # round only collects; each round's route comes from its own route seed
    assert (work / "round1" / "model" / "config.json").is_file()
    assert not (work / "round2" / "model").exists()
    assert (work / "round2" / "collected").is_file()
    r1 = json.loads((work / "round1" / "model" / "config.json").read_text())["metadata"]
    assert r1["train"]["init"] == str(work / "lm0" / "model") and r1["step"] == 2
    final_data = work / "data-7200"
    expert = _routes(data)
    assert len(expert) == 2
    assert sorted(_routes(final_data)) == sorted(
        expert + [f"{SCENARIO}/seed07100", f"{SCENARIO}/seed07200"])
    for seed in (7100, 7200):
        entry = json.loads((final_data / SCENARIO / f"seed0{seed}" /
                            "collect_entries.json").read_text())
        assert entry["policy_frames"] > 0          # the chain's model drove it

    # the final stage: from the kept encoder (frozen) on everything, with candidate 42's flags
    meta = json.loads((out / "model" / "config.json").read_text())["metadata"]
    t = meta["train"]
    assert (meta["step"], t["steps"], t["seed"]) == (3, 3, 1)
    assert (t["init"], t["data"]) == (str(work / "enc"), str(final_data))
    assert (t["lm_frame_stride"], t["clip_frames"]) == (6, 150)
    assert (t["instruction_weight"], t["counterfactual"]) == (0.5, 0.5)
    kept = load_file(str(src / ENCODER_FILE))
    got = load_file(str(out / "model" / "model.safetensors"))
    enc = [k for k in got if k.startswith("encoder.")]
    assert enc and sorted(enc) == sorted(kept)
    assert all(torch.equal(kept[k], got[k]) for k in enc)

    # the checkpoint: the final model's files, next to the card that was there
    for f in ("config.json", "model.safetensors", "tokenizer.json"):
        assert _sha(ckpt / f) == _sha(out / "model" / f), f
    assert (ckpt / "MODEL_CARD.md").read_text() == "card\n"

    # a second run finds every stage's result and trains nothing
    before = _sha(out / "model" / "model.safetensors")
    log = run()
    assert "[train]" not in log and "[collect]" not in log
    assert _sha(out / "model" / "model.safetensors") == before == _sha(ckpt / "model.safetensors")
