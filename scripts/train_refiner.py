"""Train a point network to predict hand poses from voxels, refine them with torchhand.nn.HandRefiner, and compare
with a network trained with torchhand.nn.mixture_nll alone (no labels). See scripts/refiner_example.py.

Usage: python scripts/train_refiner.py [--out DIR] [--quick] [--threads N] [--train-samples S] [--test-samples S]
       [--epochs E] [--self-epochs E]
Writes DIR/results.json, DIR/train_refiner.png and DIR/networks.pt (atomically) and prints the results table;
the label sets are generated into DIR/labels_train and DIR/labels_test (a rerun reuses them). --quick is a smoke
run of seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from refiner_example import TrainConfig, format_table, run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/train_refiner", help="output folder (default: out/train_refiner)")
    parser.add_argument("--quick", action="store_true", help="a smoke run: tiny sets, a few epochs")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1: far less noisy when shared)")
    for name in ("train-samples", "test-samples", "epochs", "self-epochs"):
        parser.add_argument(f"--{name}", type=int, default=None, help="override the default (or --quick) setting")
    args = parser.parse_args(argv)
    overrides = {"out": args.out, "threads": args.threads}
    for name in ("train_samples", "test_samples", "epochs", "self_epochs"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    config = TrainConfig.quick(**overrides) if args.quick else TrainConfig(**overrides)
    print(f"config: {dataclasses.asdict(config)}")
    payload = run(config)
    print()
    print(format_table(payload["results"]))
    print()
    for name, t in payload["targets"].items():
        print(f"{name}: {t['value']:.3f} (bound {t['bound']:.3f}) -> {'met' if t['met'] else 'NOT met'}")
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in payload["timing_s"].items())
    print(f"refiner: {payload['refiner']}; time: {timing}")
    print(f"wrote {config.out}/results.json and {config.out}/train_refiner.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
