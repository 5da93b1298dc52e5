"""Training throughput (img/s) per architecture and setting, on the real training step of ``optimize.trainer``.

Each row times full steps — batch augmentation (``augment.apply``), the contract's normalisation, forward,
backward and an AdamW step — after warm-up, for a fixed wall-clock budget, on random uint8 faces (throughput does
not depend on the pixels). Run it with the machine otherwise idle; it prints a Markdown table and a JSON line.

    python benchmarks/bench_train.py                       # the default grid
    python benchmarks/bench_train.py --arch fer_vgg:32-64-128-256 --arch fer_vgg:64-128-256-512 --seconds 20
    python benchmarks/bench_train.py --arch fer_vgg:48-96-192-384 --precision fp32 --mode eager --mode compile

``--mode compile`` wraps the model in ``torch.compile`` (inductor; its compile time is reported apart and not
timed). Each row also gives the share of a step spent on the batch's augmentation and normalisation alone (timed
over the same batches), which no model setting changes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ferry import config as cfgio, hostinfo  # noqa: E402
from ferry.hostinfo import cpu_model_and_flags  # noqa: E402
from ferry_robot.preprocess import Preprocess  # noqa: E402
from models import registry  # noqa: E402
from optimize import augment, trainer  # noqa: E402

DEFAULT_ARCHS = ["fer_vgg:32-64-128-256", "fer_vgg:48-96-192-384", "fer_vgg:64-128-256-512"]


def build(spec: str) -> tuple[torch.nn.Module, Preprocess]:
    """``arch`` or ``arch:w1-w2-...`` (ferry nets) or ``arch@size`` (timm nets at an input size)."""
    arch, _, rest = spec.partition(":")
    arch, _, size = arch.partition("@")
    kw = {"widths": tuple(int(w) for w in rest.split("-"))} if rest else {}
    s = registry.spec(arch)
    px = int(size) if size else s.input_size
    c = 1 if s.color == "gray" else 3
    pre = Preprocess(size=(px, px), color=s.color, mean=(0.5,) * c, std=(0.25,) * c)
    return registry.build(arch, in_chans=c, **kw), pre


def time_steps(model: torch.nn.Module, pre: Preprocess, batch: int, bf16: bool, seconds: float,
               compile_: bool = False, aug: augment.AugConfig | None = None,
               channels_last: bool = True) -> dict[str, float]:
    """{img_per_s, augment_share, compile_s}: full steps per second after warm-up, the share of the input
    pipeline (augmentation + normalisation) in a step, and the seconds the warm-up took (incl. compilation)."""
    fmt = torch.channels_last if channels_last else torch.contiguous_format  # the trainer's: channels_last
    model = model.to(memory_format=fmt).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    net = torch.compile(model) if compile_ else model
    h, w = pre.size
    images = torch.randint(0, 256, (batch * 4, h, w), dtype=torch.uint8)
    labels = torch.randint(0, 7, (batch * 4,))
    params = augment.sample_params(batch * 4, aug or augment.AugConfig(), torch.Generator().manual_seed(0))

    def step(i: int) -> None:
        sl = slice((i % 4) * batch, (i % 4 + 1) * batch)
        x = trainer.to_input(augment.apply(images[sl], params[sl]), pre).contiguous(memory_format=fmt)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            logits = net(x)
        loss = F.cross_entropy(logits.float(), labels[sl])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    t0 = time.perf_counter()
    for i in range(3):  # warm-up: oneDNN picks its kernels here (and inductor compiles)
        step(i)
    warm_s = time.perf_counter() - t0
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        step(n)
        n += 1
    step_s = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for i in range(n):
        trainer.to_input(augment.apply(images[(i % 4) * batch:(i % 4 + 1) * batch],
                                       params[(i % 4) * batch:(i % 4 + 1) * batch]), pre)
    input_s = (time.perf_counter() - t0) / n
    return {"img_per_s": batch / step_s, "augment_share": input_s / step_s, "compile_s": warm_s}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", action="append", help=f"arch spec (repeatable; default {DEFAULT_ARCHS})")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=15.0, help="timed wall-clock per row after warm-up")
    ap.add_argument("--precision", action="append", choices=["fp32", "bf16"], help="default: both")
    ap.add_argument("--mode", action="append", choices=["eager", "compile"], help="default: eager")
    ap.add_argument("--layout", action="append", choices=["channels_last", "contiguous"],
                    help="the model's and the batch's memory format (default: channels_last, the trainer's)")
    ap.add_argument("--aug-from", type=Path, help="a recipe whose [aug] table the steps use (default: AugConfig())")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    cpu, flags = cpu_model_and_flags()
    isa = hostinfo.isa(flags)
    rows = []
    try:  # the recipe as the stages read it: its extends chain resolved, its [aug] keys typed
        aug = cfgio.from_dict(augment.AugConfig, cfgio.read_toml(args.aug_from).get("aug", {}),
                              f"{args.aug_from} [aug]") if args.aug_from else None
    except cfgio.ConfigError as e:
        print(f"error: --aug-from: {e}", file=sys.stderr)
        return 2
    print(f"CPU: {cpu}; ISA: {' '.join(isa)}; torch {torch.__version__}; {args.threads} threads; batch {args.batch}")
    print("| arch | params | MACs/img | precision | mode, layout | img/s | input share | warm-up s |\n"
          "|---|---|---|---|---|---|---|---|")
    for spec in args.arch or DEFAULT_ARCHS:
        for prec in args.precision or ["fp32", "bf16"]:
            for mode, layout in itertools.product(args.mode or ["eager"], args.layout or ["channels_last"]):
                model, pre = build(spec)
                params = registry.count_params(model)
                macs = registry.count_macs(model, (1, pre.channels, *pre.size))
                r = time_steps(model, pre, args.batch, prec == "bf16", args.seconds,
                               compile_=mode == "compile", aug=aug, channels_last=layout == "channels_last")
                rows.append({"arch": spec, "params": params, "macs": macs, "precision": prec, "mode": mode,
                             "layout": layout, **r})
                print(f"| {spec} @{pre.size[0]}px | {params / 1e6:.2f} M | {macs / 1e6:.0f} M | {prec} | "
                      f"{mode}, {layout} | "
                      f"{r['img_per_s']:.0f} | {r['augment_share']:.0%} | {r['compile_s']:.1f} |", flush=True)
    print(json.dumps({"cpu": cpu, "isa": isa, "threads": args.threads, "batch": args.batch, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
