"""Precision: per-stage errors on unseen insertion keyframes, and the rotation-reading probe's
learning curves (``experiments/rotation_probe``), read from their result files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from benchmarks.common import markdown_table
from benchmarks.results_sections.common import load, result_paths
from vihe.training.config import TRAINING_PRESETS


def insertion_keyframes_rows(result: dict) -> list[dict]:
    """One row per policy, task and stage of an ``insertion_keyframes.py`` result."""
    rows = []
    for policy, tasks in result["policies"].items():
        for task, report in tasks.items():
            for stage in sorted(k for k in report if k.startswith("stage")) + [k for k in report if k == "ensemble"]:
                s = report[stage]
                rows.append(
                    {
                        "policy": f"`{policy}`",
                        "task": task.removesuffix("-v1"),
                        "stage": stage,
                        "rotation mean / median (deg)": f"{s['rot_err_deg_mean']:.1f} / {s['rot_err_deg_median']:.1f}",
                        "per axis x / y / z, median (p90)": " / ".join(
                            f"{m:.1f} ({q:.1f})"
                            for m, q in zip(s["rot_err_axes_deg_median"], s["rot_err_axes_deg_p90"], strict=True)
                        ),
                        "translation median (cm)": f"{s['trans_err_cm_median']:.2f}",
                        "within 3 mm and 2.5°": f"{s['within_3mm_2.5deg']:.2f}",
                        "samples": report["samples"],
                    }
                )
    return rows


def insertion_keyframes_section() -> list[str]:
    """``experiments/insertion_precision/insertion_keyframes.py``: every stage of each policy on the
    keyframes of insertion demonstrations it was not trained on."""
    r = load("insertion_keyframes_offline.json")
    if r is None:
        return []
    rows = insertion_keyframes_rows(r)
    return [
        "## Per-stage errors on unseen insertion keyframes (`experiments/insertion_precision/insertion_keyframes.py`)",
        "",
        (
            f"Keyframes of freshly generated demonstrations ({', '.join(Path(d).name for d in r['data'])}), "
            "each stage as the policy acts (its in-hand rigs at the previous stage's answer); `ensemble` is the "
            "consensus over turned scenes the shipped policies act on. Per axis: the error rotation's extrinsic "
            "xyz angles in the recorded gripper frame (z turns about the fingers)."
        ),
        "",
        markdown_table(rows, list(rows[0])),
        "",
        *fine_tuned_keyframes_section(),
    ]


def fine_tuned_keyframes_section() -> list[str]:
    """The same measure for the trained variants of ``experiments/insertion_precision``
    (``insertion_keyframes_offline_<variant>.json``), with how each was trained where its result
    records it."""
    results = [json.loads(p.read_text()) for p in result_paths("insertion_keyframes_offline_*.json")]
    if not results:
        return []
    rows, seen = [], set()
    for r in results:
        for row in insertion_keyframes_rows(r):
            key = (row["policy"], row["task"], row["stage"], tuple(r["data"]))
            ensemble = row["stage"] == "ensemble" and not r.get("overrides")  # the shipped policies' own: above
            if not ensemble and key not in seen:  # the shipped VIHE beside each variant, once
                seen.add(key)
                rows.append(row)
    described = {name: t for r in results for name, t in r.get("trained", {}).items() if "init_from" in t}
    trained = [
        {
            "policy": f"`{name}`",
            "step": t.get("step", "-"),
            "rotation reader": t.get("rotation_reader") or "-",
            "started from": t["init_from"] or "scratch",
            "in-hand turns": t.get("in_hand_turns", "-"),
            "decision weights": ", ".join(f"{w:g}" for w in t["decision_weights"]) if "decision_weights" in t else "-",
            "tensors loaded / new / widened": _tensor_counts(t.get("tensors")),
        }
        for name, t in described.items()  # runs (the shipped policies are described above), each once
    ]
    data = sorted({Path(d).parent.name + "/" + Path(d).name for r in results for d in r["data"]})
    return [
        (
            "Variants trained in `experiments/insertion_precision` and beside it (their demonstrations and "
            "commands: that study's README), on keyframes of demonstrations none of them saw "
            f"({', '.join(data)}):"
        ),
        "",
        *([markdown_table(trained, list(trained[0])), ""] if trained else []),
        markdown_table(rows, list(rows[0])),
        "",
    ]


def _tensor_counts(counts: dict | None) -> str:
    """``init_from.json``'s counts: tensors taken from the source, started afresh (absent there or
    reshaped), widened."""
    if not counts:
        return "-"
    return (
        f"{counts.get('loaded', 0)} / {counts.get('fresh', 0) + counts.get('reshaped', 0)} / {counts.get('widened', 0)}"
    )


def probe_rows() -> list[dict]:
    """Finished probe runs (a stopped run's file holds its curve so far, marked ``partial``)."""
    runs = [{**json.loads(p.read_text()), "file": p.name} for p in result_paths("probe_*.json")]
    return [r for r in runs if not r.get("partial")]


_DEFAULT_SCENES = {"kinds": ["peg", "plug", "box"], "yaw_deg": 60.0, "tilt_deg": 10.0}


def _scene_label(run: dict) -> str:
    """What a run changed of the probe's default scenes, in-hand turns and training (its start and
    optimisation settings), for its row's label."""
    spec, parts = run["scenes"], []
    if "data" in spec:  # trained and held out on real demonstrations (the probe's --data)
        parts.append(
            f"decision {spec['decision']} of demonstrations {', '.join(spec['data'])}, "
            f"held out on {', '.join(spec['eval_data'])}"
        )
    else:
        if spec["kinds"] != _DEFAULT_SCENES["kinds"]:
            parts.append(", ".join(spec["kinds"]))
        if spec["tilt_deg"] != _DEFAULT_SCENES["tilt_deg"] or spec["yaw_deg"] != _DEFAULT_SCENES["yaw_deg"]:
            parts.append(f"yaw ±{spec['yaw_deg']:.0f}°, tilt ±{spec['tilt_deg']:.0f}°")
        if run.get("scene_pool") not in (None, "fresh"):
            parts.append(f"a pool of {run['scene_pool']} scenes")
    if run.get("scene_augmentation"):
        parts.append("scene augmentation")
    # a reference row's overrides are all its own; a VIHE row's design names its own, so only the
    # ones added to it (``extra_overrides``; older files: none recorded)
    reference = run["design"].startswith("reference:")
    extra = run.get("config_overrides", []) if reference else run.get("extra_overrides", [])
    if extra:
        parts.append(", ".join(f"`{o}`" for o in extra))
    # a VIHE row trained otherwise than at cpu-small's settings (the probe's --train-set)
    init, trained = run.get("init_from"), run.get("training_settings") or {}
    if init:
        mode = trained.get("init_reshaped", "error")
        parts.append(f"from `{init['init_from']}` ({init.get('reshaped', 0)} reshaped tensors: {mode})")
    preset = json.loads(json.dumps(dataclasses.asdict(TRAINING_PRESETS["cpu-small"])))  # tuples as JSON lists
    changed = [
        f"{k} {v:g}" if isinstance(v, float) else f"{k} {v}"
        for k, v in trained.items()
        if k in preset and k not in ("init_from", "init_reshaped") and v != preset[k]
    ]
    if changed:
        parts.append(", ".join(changed))
    return f" [{'; '.join(parts)}]" if parts else ""


def rotation_probe_section(out_dir: Path) -> list[str]:
    """``experiments/rotation_probe``: held-out rotation error per stage against samples seen, per
    head design, beside plain CNNs reading the same renders."""
    runs = probe_rows()
    if not runs:
        return []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    fig, (acting, reading) = plt.subplots(1, 2, figsize=(12, 8))
    for number, run in enumerate(runs, 1):
        # the plot's legend names a run by its number and design; the table row of that number says the rest
        curve, last, scene = run["curve"], run["curve"][-1], _scene_label(run)
        tag = f"[{number}] {run['design']}"
        x = [p["samples"] for p in curve]
        if "chained" in last:
            c, p = last["chained"], last["at_perturbed_truth"]
            rot = [c[f"stage{s}"]["rotation_median_deg"] for s in range(3)]
            rows.append(
                {
                    "design": f"[{number}] " + run["design"] + scene + f" (`{run['file']}`)",
                    "samples": last["samples"],
                    "stage 0 / 1 / 2 rotation median (deg)": " / ".join(f"{v:.1f}" for v in rot),
                    "stage 2 / stage 0": f"{rot[2] / rot[0]:.2f}",
                    "stage 2 translation median (cm)": f"{c['stage2']['translation_median_cm']:.2f}",
                    "rig at perturbed truth: stage 1 / 2 (no correction)": " / ".join(
                        f"{p[s]['rotation_median_deg']:.1f} ({p[s]['no_correction_rotation_median_deg']:.1f})"
                        for s in ("stage1", "stage2")
                    ),
                    # the same with the windows read at the true position, as the reference CNNs crop
                    "the same, windows at the true position": " / ".join(
                        f"{w[s]['rotation_median_deg']:.1f}" for s in ("stage1", "stage2")
                    )
                    if (w := last.get("at_perturbed_truth_windows_at_truth"))
                    else "-",
                }
            )
            stage2 = [q["chained"]["stage2"]["rotation_median_deg"] for q in curve]
            (line,) = acting.plot(x, stage2, label=tag)
            reading.plot(
                x,
                [q["at_perturbed_truth"]["stage2"]["rotation_median_deg"] for q in curve],
                color=line.get_color(),
                label=tag,
            )
            if all("at_perturbed_truth_windows_at_truth" in q for q in curve):
                reading.plot(
                    x,
                    [q["at_perturbed_truth_windows_at_truth"]["stage2"]["rotation_median_deg"] for q in curve],
                    ":",
                    color=line.get_color(),
                    label=tag + ", windows at the truth",
                )
        else:
            h = last["held_out"]
            rows.append(
                {
                    "design": f"[{number}] {run['design']}: {run['regresses']} "
                    f"({run.get('optimiser', 'AdamW 0.001')}){scene} (`{run['file']}`)",
                    "samples": last["samples"],
                    "stage 0 / 1 / 2 rotation median (deg)": f"{h['rotation_median_deg']:.1f}",
                    "stage 2 / stage 0": "-",
                    "stage 2 translation median (cm)": "-",
                    "rig at perturbed truth: stage 1 / 2 (no correction)": "-",
                    "the same, windows at the true position": "-",
                }
            )
            axis = acting if run["design"].endswith("stage0") else reading
            label = tag + (" (LAMB)" if "LAMB" in run.get("optimiser", "") else "")
            axis.plot(x, [q["held_out"]["rotation_median_deg"] for q in curve], "--", label=label)
    synthetic = [r for r in runs if "kinds" in r["scenes"]] or runs
    base = next((r for r in synthetic if r["scenes"] == _DEFAULT_SCENES), synthetic[0])
    blind = base["scene_blind_rotation_median_deg"]
    acting.axhline(blind, color="grey", lw=0.8, label="scene-blind answer (default scenes)")
    acting.set(xlabel="training samples", ylabel="median rotation error (deg)", title="acting: stage 2 (chained)")
    reading.set(xlabel="training samples", title="in-hand rig at the perturbed truth: its turn read")
    for axis in (acting, reading):
        axis.set_ylim(bottom=0)
        axis.legend(fontsize=6, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.12))
    fig.tight_layout()
    png = out_dir / "rotation_probe.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    spec = {**_DEFAULT_SCENES, **base["scenes"]}
    return [
        "## The rotation-reading probe (`experiments/rotation_probe`)",
        "",
        (
            f"Synthetic scenes of one asymmetric object ({', '.join(spec['kinds'])}) at yaw ±{spec['yaw_deg']:.0f}°, "
            f"roll and pitch ±{spec['tilt_deg']:.0f}°; the target a fixed grasp in the object's frame; every training "
            f"sample a fresh scene unless a row says otherwise; {base['eval_scenes']} held-out scenes. A scene-blind "
            f"answer errs {base['scene_blind_rotation_median_deg']:.1f}° (median). A row in brackets names what it "
            "changed: other objects (the charger: ManiSkill's PlugCharger shape), ranges, the in-hand rigs' turns, "
            "a fixed pool of scenes, or real demonstrations' samples of one decision instead of synthetic scenes."
        ),
        "",
        f"![rotation error against samples]({png.name})",
        "",
        markdown_table(rows, list(rows[0])),
        "",
    ]
