"""Issue 12's measurements: the training ablation, the g = 9 path error, and the architecture x grid table.

    python bench/operators.py ablation --seed-data S.zarr --early-data E.zarr --minutes 2 --out runs/ablation
    python bench/operators.py path --model DIR             # g = 9 path error of a seed model
    python bench/operators.py table --model deeponet=DIR --model fno=DIR --out runs/operators
    python bench/operators.py table --truth second_order --grids 51,101,201,401 --model deeponet=DIR ...
                                                           # the resolution table (second-order models)

The ablation trains each variant for the same wall-clock budget on this machine (shared CPU:
timings are inflated and vary with the load; the epochs each variant got are in the table).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import tisim

#: (name, plan, plan overrides, dataset key) — each row adds one change to the row above it
ABLATION = [
    ("light (MSE, scalar normalisation, StepLR)", "light", {}, "seed"),
    ("+ per-point normalisation", "light", {"architecture": "accurate"}, "seed"),
    ("+ relative-L2 loss", "light", {"architecture": "accurate", "loss": "relative_l2"}, "seed"),
    ("+ cosine fitted to the budget, batch 64, lr 2e-3", "accurate", {"points_per_step": None}, "seed"),
    ("+ 600 random triangle points per step", "accurate", {}, "seed"),
    ("+ early-transient samples (= accurate)", "accurate", {}, "early"),
]


def g9_path(model: str) -> dict:
    run = tisim.simulate("seed-T1", kernel={"source": "neural", "model": model, "reference": True},
                         output={"field_plants": 1})
    errors = run.logs.kernel_error[:, 0]
    return {"kernel_rel_l2_mean": float(errors[errors == errors].mean()), "kernel_rel_l2_max": float(errors.max()),
            "final_u_l2": run.summary["final_u_l2"][0]}


def ablation(seed_data: str, early_data: str, minutes: float, out: Path) -> list[dict]:
    from tisim.neural.training import train

    rows = []
    for i, (name, plan, overrides, data) in enumerate(ABLATION):
        overrides = {**overrides, "budget_minutes": minutes}
        model = out / f"variant-{i}"
        metrics = train(seed_data if data == "seed" else early_data, plan, model, plan_overrides=overrides)
        row = {"variant": name, "plan": plan, "overrides": overrides, "data": data, "epochs": metrics["epochs_done"],
               "train_s": metrics["train_seconds"], "test": metrics["test"], "g9_path": g9_path(str(model))}
        rows.append(row)
        print(json.dumps(row))
        (out / "ablation.json").write_text(json.dumps(rows, indent=2))
    lines = [f"| variant ({minutes} min each) | epochs | test mean | median | p90 | max | sup | g = 9 path mean |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t = r["test"]
        lines.append(f"| {r['variant']} | {r['epochs']} | {t['mean']:.2%} | {t['median']:.2%} | {t['p90']:.2%} | "
                     f"{t['max']:.2%} | {t['sup']:.3g} | {r['g9_path']['kernel_rel_l2_mean']:.2%} |")
    (out / "ablation.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    a = sub.add_parser("ablation")
    a.add_argument("--seed-data", required=True)
    a.add_argument("--early-data", required=True)
    a.add_argument("--minutes", type=float, default=2.0)
    a.add_argument("--out", default="runs/ablation")
    p = sub.add_parser("path")
    p.add_argument("--model", required=True)
    t = sub.add_parser("table")
    t.add_argument("--model", action="append", required=True, help="NAME=DIR, repeatable")
    t.add_argument("--out", default="runs/operators")
    t.add_argument("--plants", type=int, default=8)
    t.add_argument("--truth", choices=("seed", "second_order"), default="seed",
                   help="reference kernel of each grid (second_order for models trained on a *-second-order recipe)")
    t.add_argument("--grids", default="51,101,201", help="comma-separated N")
    args = parser.parse_args()
    tisim.init(arch="cpu")
    if args.command == "ablation":
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        ablation(args.seed_data, args.early_data, args.minutes, out)
    elif args.command == "path":
        print(json.dumps(g9_path(args.model), indent=2))
    else:
        from tisim.experiments.operators import run_operators

        report = run_operators(dict(m.split("=", 1) for m in args.model), args.out, plants=args.plants,
                               truth=args.truth, grids=tuple(int(n) for n in args.grids.split(",")))
        print((Path(args.out) / "report.md").read_text())
        del report


if __name__ == "__main__":
    main()
