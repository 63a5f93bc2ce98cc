"""Do a policy's relative stages read their own rig's turn? Every keyframe sample of the given
demonstrations is run with each in-hand rig placed at the ground truth turned by a known yaw ``d``
about the gripper's approach axis (the perturbation training draws); a stage that reads its views
answers the relative yaw ``-d``, one that learned only the prior answers the same for every ``d``.

    .venv/bin/python -m experiments.rotation_refinement.rig_turn_probe \
        --policy experiments/recipe_variants/weights/vihe-d40 \
        --data outputs/recipe-d40/demos/PickCube-v1 outputs/recipe-d40/demos/StackCube-v1 \
        [--offsets -30 -20 -10 0 10 20 30] [--samples 64] \
        [--json experiments/rotation_refinement/results/rig_turn_probe.json]

Per stage and offset: the median answered relative yaw and the median error against ``-d``; per
stage the least-squares ``gain`` of the answer against ``-d`` (1: the turn is read in full, 0:
ignored). Only the stage being probed has its rig moved (the earlier stages' rigs sit at the
ground truth), so each row isolates one stage's reading.

Per stage also a ``readout``: how much of the turn the head's own inputs carry (the pooled features
its MLP reads, ``ActionHead.pooled_inputs``, as the MLP receives them). A ridge regression from
them to ``-d`` is fitted on two thirds of the samples (all offsets; the penalty chosen by 3-fold
cross-validation over those samples) and scored on the other third: its correlation with ``-d`` and mean absolute error,
against the error of always answering the mean. A head that answers the prior while its inputs
read the turn has not learned what it is given; inputs that do not read it mean the network never
extracts it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent

from benchmarks.common import markdown_table, write_json


def linear_readout(X, y, groups, penalties=(0.1, 1.0, 10.0, 100.0, 1000.0)) -> dict:
    """Ridge regression ``y ~ X`` scored on held-out groups (samples). ``X (n, D)``, ``y (n,)``,
    ``groups (n,)`` ints: the first two thirds of the groups fit, the rest score. Returns the
    held-out ``correlation``, ``mae`` and ``mae_constant`` (always the fitted mean), and the
    chosen ``penalty``."""
    import numpy as np

    X, y, groups = np.asarray(X, dtype=np.float64), np.asarray(y, dtype=np.float64), np.asarray(groups)
    ids = np.unique(groups)
    fit_ids = ids[: len(ids) * 2 // 3]
    fit = np.isin(groups, fit_ids)

    def solve(rows, penalty):
        mu, sd = X[rows].mean(0), X[rows].std(0) + 1e-6
        A = (X[rows] - mu) / sd
        w = np.linalg.solve(A.T @ A + penalty * np.eye(A.shape[1]), A.T @ (y[rows] - y[rows].mean()))
        return lambda Z: ((Z - mu) / sd) @ w + y[rows].mean()

    def cv_error(penalty):
        folds = np.array_split(fit_ids, 3)
        errors = []
        for fold in folds:
            held = np.isin(groups, fold)
            predict = solve(fit & ~held, penalty)
            errors.append(np.abs(predict(X[held]) - y[held]).mean())
        return float(np.mean(errors))

    penalty = min(penalties, key=cv_error)
    predicted = solve(fit, penalty)(X[~fit])
    truth = y[~fit]
    return {
        "correlation": float(np.corrcoef(predicted, truth)[0, 1]) if predicted.std() > 0 else 0.0,
        "mae": float(np.abs(predicted - truth).mean()),
        "mae_constant": float(np.abs(y[fit].mean() - truth).mean()),
        "penalty": penalty,
        "held_out": int((~fit).sum()),
    }


def probe(policy, batch: dict, offsets: list[float]) -> dict:
    """``{stage: {"answers": [median per offset], "errors": [...], "gain": g, "readout": {...}}}``
    for stages >= 1 (:func:`linear_readout` of the head's inputs)."""
    import math

    import torch

    from vihe.geometry.se3 import euler_to_matrix, make_transform, matrix_to_pose, pose_to_matrix

    gt = batch["pose"].float()
    n = gt.shape[0]
    T = pose_to_matrix(gt)
    language = policy.encode_language(batch["instruction"])
    proprio = policy.proprio_input(batch["proprio"], batch.get("gripper_pose"))
    out = {}
    inputs = []  # what the probed head reads, per run
    for stage in range(1, policy.config.num_stages):
        head = policy.heads[stage]
        # The MLP's own input: the pooled features (standardised where network.head_input_norm
        # says so, which a standardising readout cannot tell apart), not computed a second time.
        hook = head.mlp.register_forward_pre_hook(lambda _module, args: inputs.append(args[0].float()))
        answers, errors, xs, ys = [], [], [], []
        for d in offsets:
            D = euler_to_matrix(torch.tensor([[0.0, 0.0, math.radians(d)]]).expand(n, 3))
            turned = matrix_to_pose(make_transform(T[:, :3, :3] @ D, gt[:, :3]))

            def place(s, _previous, turned=turned, stage=stage):
                return turned if s == stage else gt

            with torch.no_grad():
                results = policy.run_stages(
                    batch["points"], batch["colors"], batch["valid"], proprio, language, stage + 1, place
                )
            yaw = torch.rad2deg(policy.stage_rotation(results[stage]))[:, 2]
            answers.append(float(yaw.median()))
            errors.append(float((yaw + d).abs().median()))
            xs += [-d] * n
            ys += yaw.tolist()
        hook.remove()
        x = torch.tensor(xs, dtype=torch.float64)
        y = torch.tensor(ys, dtype=torch.float64)
        xc = x - x.mean()
        gain = float((xc * (y - y.mean())).sum() / (xc * xc).sum().clamp(min=1e-12))
        features = torch.cat(inputs).numpy()
        inputs.clear()
        readout = linear_readout(features, xs, [i % n for i in range(len(xs))])
        out[stage] = {"answers": answers, "errors": errors, "gain": gain, "readout": readout}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", default="pretrained")
    parser.add_argument("--data", nargs="+", required=True)
    parser.add_argument("--offsets", nargs="+", type=float, default=[-30, -20, -10, 0, 10, 20, 30])
    parser.add_argument("--samples", type=int, default=64, help="keyframe samples drawn per --data folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", default=str(REPO / "outputs" / "cache"))
    parser.add_argument("--json", default=str(HERE / "results" / "rig_turn_probe.json"))
    args = parser.parse_args()

    import torch

    from vihe.policies.factory import make_policy
    from vihe.training.loop import load_datasets

    policy = make_policy(args.policy, device="cpu")
    policy.eval()
    if policy.config.num_stages < 2 or not policy.config.action.relative_refinement:
        raise SystemExit(f"{args.policy}: no relative in-hand stage to probe")
    result = {"policy": args.policy, "offsets_deg": args.offsets, "seed": args.seed, "data": {}}
    table = []
    for data in args.data:
        dataset = load_datasets(policy.config, [data], args.cache, keyframes_only=True)
        g = torch.Generator().manual_seed(args.seed)
        chosen = torch.randperm(len(dataset), generator=g)[: args.samples].tolist()
        rows = probe(policy, dataset.batch(chosen, random_instruction=False), args.offsets)
        result["data"][data] = {"samples": len(chosen), "stages": rows}
        for stage, row in rows.items():
            table.append(
                {
                    "data": Path(data).name,
                    "stage": stage,
                    "gain": f"{row['gain']:.2f}",
                    "inputs' readout r (MAE / constant)": "{correlation:.2f} ({mae:.1f}° / {mae_constant:.1f}°)".format(
                        **row["readout"]
                    ),
                    **{
                        f"{d:+g}°": f"{a:+.1f} ({e:.1f})"
                        for d, a, e in zip(args.offsets, row["answers"], row["errors"])
                    },
                }
            )
    write_json(args.json, result)
    print("answered relative yaw, median (median error against -offset), per rig offset")
    print(markdown_table(table, list(table[0])))


if __name__ == "__main__":
    main()
