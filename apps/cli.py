"""`vldrive` command line: `serve` (the policy server), `info` (parameter counts on the meta
device), `smoke` (timed model steps on synthetic sensors: encoder → CCDP → MEFA → LM →
heads → PID controller), and `collect`, `train`, `eval`, `drive` (closed-loop routes, with the
expert-controller driver) from their own modules."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time


def param_report(preset: str) -> dict:
    """Per-component parameter counts, computed on the meta device (nothing allocated)."""
    import torch

    from vldrive.config import VLDriveConfig
    from vldrive.model import VLDrive

    cfg = VLDriveConfig.from_name(preset)
    with torch.device("meta"):
        m = VLDrive(cfg, with_reconstruction=True)

    def count(mod) -> int:
        return sum(p.numel() for p in mod.parameters())

    lm = cfg.lm
    comps = {
        "encoder": count(m.encoder),
        "ccdp_scorer": count(m.scorer),
        "mefa_temporal": count(m.mefa.temporal),
        "mefa_qformer": count(m.mefa) - count(m.mefa.temporal) - count(m.mefa.lm_proj),
        "mefa_lm_proj": count(m.mefa.lm_proj),
        "lm_embed": count(m.lm.embed_tokens),
        "lm_layers": count(m.lm.layers) + count(m.lm.norm),
        "heads": count(m.heads),
    }
    serving = sum(comps.values())
    return {
        "preset": preset,
        "components": comps,
        "serving_total": serving,
        "training_only": {"ccdp_reconstruction": count(m.reconstructor)},
        "not_built": {
            # VLDrive reads hidden states; the LLM's vocabulary projection is never used
            "lm_output_head": lm.vocab_size * lm.hidden,
            # LMDrive's BERT Q-Former carries a 30522×768 word-embedding table (+ positions);
            # ours has no text branch (queries are kept visual tokens)
            "lmdrive_qformer_text_embeddings": 30522 * 768 + 512 * 768,
        },
    }


def _fmt(n: int) -> str:
    return f"{n / 1e9:.3f} B" if n >= 1e9 else f"{n / 1e6:.2f} M"


def cmd_info(args) -> int:
    rep = param_report(args.preset)
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    print(f"preset {rep['preset']}")
    for k, v in rep["components"].items():
        print(f"  {k:<34} {v:>15,d}  {_fmt(v):>10}")
    print(f"  {'serving total':<34} {rep['serving_total']:>15,d}  {_fmt(rep['serving_total']):>10}")
    for group in ("training_only", "not_built"):
        for k, v in rep[group].items():
            print(f"  ({group}) {k:<{33 - len(group)}} {v:>15,d}  {_fmt(v):>10}")
    return 0


def cmd_smoke(args) -> int:
    import torch

    from vldrive.checkpoint import load_checkpoint, parse_dtype
    from vldrive.config import VLDriveConfig
    from vldrive.control import Controller
    from vldrive.model import VLDrive
    from vldrive.synthetic import synthetic_sensors
    from vldrive.tokenizer import default_tokenizer

    torch.set_num_threads(args.threads)
    if args.checkpoint:
        model, tok = load_checkpoint(args.checkpoint, dtype=args.dtype)
    else:
        torch.manual_seed(0)
        model = VLDrive(VLDriveConfig.from_name(args.preset)).to(parse_dtype(args.dtype)).eval()
        tok = default_tokenizer()
    state = model.new_state()
    model.set_instruction(state, model.check_text(args.instruction, "instruction", tok))
    ctrl = Controller()
    g = torch.Generator().manual_seed(0)
    times = []
    print(f"{model.cfg.name}  dtype={args.dtype}  threads={args.threads}  "
          f"instruction={args.instruction!r}")
    with torch.inference_mode():
        for i in range(args.steps):
            x = synthetic_sensors(model.cfg.encoder, 1, generator=g, speed=4.0)
            t0 = time.perf_counter()
            r = model.step([state], model.encode(x))[0]
            c = ctrl.step(r.waypoints.numpy(), 4.0)
            times.append(time.perf_counter() - t0)
            print(f"  step {i:3d}  {times[-1] * 1e3:7.1f} ms  kept {r.kept_tokens:3d}  "
                  f"steer {c.steer:+.3f} throttle {c.throttle:.3f} brake {int(c.brake)}  "
                  f"p_end {r.end_prob:.3f}")
    warm = sorted(times[1:]) or times
    print(f"median {warm[len(warm) // 2] * 1e3:.1f} ms/step "
          f"({1 / warm[len(warm) // 2]:.1f} steps/s); cached frames {state.vis.n_frames}, "
          f"state {state.nbytes() / 1e6:.2f} MB")
    return 0


def cmd_serve(args) -> int:
    # Must happen before torch (and its OpenMP runtime) is imported: idle OpenMP workers
    # sleep instead of spinning. With spinning workers, a 2-thread server on a 2-core machine
    # shared with one busy process (a simulator, a load generator) went from ~50 ms to ~2.5 s
    # per step; with PASSIVE it stays at ~57 ms. Set OMP_WAIT_POLICY yourself to override.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from service.server import serve
    from service.settings import ServerSettings

    return serve(ServerSettings.from_args(args))


def _unavailable(name: str, missing: str):
    def run(args) -> int:
        print(f"error: vldrive {name} needs the '{missing}' package, which this install "
              f"does not have (the server image holds the server only; pip install "
              f"'vldrive[train]' for every command)", file=sys.stderr)
        return 2
    run.unavailable = True          # its flags are unknown here: main does not refuse them
    return run


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="vldrive", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    pv = sub.add_parser("serve", help="the policy server: REST and gRPC over one engine "
                                      "(flags override VLDRIVE_* environment variables)")
    from service.settings import ServerSettings
    ServerSettings.add_arguments(pv)
    pi = sub.add_parser("info", help="parameter count per component (meta device)")
    pi.add_argument("--preset", default="vldrive-small")
    pi.add_argument("--json", action="store_true")
    ps = sub.add_parser("smoke", help="timed model steps on synthetic sensors")
    ps.add_argument("--preset", default="vldrive-small")
    ps.add_argument("--checkpoint")
    ps.add_argument("--dtype", default="fp32", choices=["fp32", "bf16"])
    ps.add_argument("--steps", type=int, default=20)
    # one process owns the machine here: use every core (2 on the dev machines)
    ps.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ps.add_argument("--instruction", default="Turn left at the next intersection.")
    # collect / train / eval / drive live in their own modules: each has add_arguments(p) and
    # run(args)
    commands = {"info": cmd_info, "smoke": cmd_smoke, "serve": cmd_serve}
    # each needs the packages listed: an install without them (the server image has no sim/)
    # still lists the command, which then says what it needs
    for name, module, needs, help_ in (
            ("collect", "apps.data.collect", ("sim",),
             "the simulator's expert drives the scenarios; writes an LMDrive-layout dataset"),
            ("train", "apps.train", (), "train VLDrive (joint loss) on LMDrive-layout data"),
            ("average", "apps.average", (),
             "the (weighted) mean of several checkpoints' weights (a model soup)"),
            ("eval", "apps.evaluate", ("sim",),
             "closed-loop DS / RC / IS per route-length split vs the expert and a floor"),
            ("drive", "apps.drive", ("sim",),
             "drive routes closed-loop and score them (vldrive-sim drive + the "
             "expert-controller driver)")):
        import importlib
        import importlib.util
        missing = [n for n in needs if importlib.util.find_spec(n) is None]
        if missing:
            sub.add_parser(name, help=f"{help_} [needs: {', '.join(missing)}]")
            commands[name] = _unavailable(name, missing[0])
            continue
        mod = importlib.import_module(module)
        mod.add_arguments(sub.add_parser(name, help=help_, description=mod.__doc__,
                                         formatter_class=argparse.RawDescriptionHelpFormatter))
        commands[name] = mod.run
    args, extra = p.parse_known_args(argv)
    if extra and getattr(commands[args.cmd], "unavailable", False) is False:
        p.error(f"unrecognized arguments: {' '.join(extra)}")
    try:
        return commands[args.cmd](args)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
