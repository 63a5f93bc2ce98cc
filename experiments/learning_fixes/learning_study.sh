#!/usr/bin/env bash
# The before/after rows of benchmarks/results/learning_protocol.json, as they were run (each row names
# the commit it ran on in "code"; rows already in the results are skipped, so this resumes).
#   49acc0b (before):  the same script copied into a checkout of that commit, fp32 forced (its
#                      default bf16 is emulated, ~10x slower, on AVX2-only CPUs)
#   55cf43f:           the fixes with uniform in-hand rotation offsets and lr 1e-3 by default
#   d58467d and later: the current defaults (normal offsets, lr 3e-3)
#   418f16b*:          run from this session's working tree while it changed; its policy, training
#                      and data code computes what 418f16b's does (only errors, CLI, config
#                      versioning and structure changed), so the rows compare with 418f16b's
set -u
cd "$(dirname "$0")/../.."
P=".venv/bin/python -m benchmarks.learning_protocol"
# current defaults
$P --variant "after:lr=3e-3,normal"
$P --ad-hoc --variant "sanity:stride0,lr=1e-2" --train 0 --test 0 --steps 100 --set augmentation.scene=false \
   --set data.frame_stride=0 --set training.lr=1e-2
# one switch back (uniform offsets, as at 55cf43f) and the learning-rate sweep
$P --variant "after:lr=3e-3" --set training.lr=3e-3 --set augmentation.in_hand_rotation_distribution=uniform
$P --variant "after:lr=1e-2" --set training.lr=1e-2 --set augmentation.in_hand_rotation_distribution=uniform
# one switch back each
$P --variant "after:rig.in_hand_frame=gripper" --set rig.in_hand_frame=gripper
$P --variant "after:detach_heatmap_weights=false" --set network.detach_heatmap_weights=false
# not run (the 400-step protocol cannot resolve them; see the 1200-step rows below)
$P --variant "after:in_hand_rotation_frame=world" --set augmentation.in_hand_rotation_frame=world
$P --variant "after:scene_pivot=workspace,no-recrop" --set augmentation.scene_pivot=workspace --set augmentation.scene_recrop=false
$P --variant "after-rvt" --config rvt-small
$P --variant "after-rvt:learned_positions=off" --config rvt-small --set network.learned_positions=off

# The 1200-step protocol (benchmarks/results/learning_protocol_1200.json): long enough for the
# in-hand stages to refine. Run with --threads 1, two rows side by side on the 2 cores.
J="--steps 1200 --json benchmarks/results/learning_protocol_1200.json"
$P --variant current $J
$P --variant rvt-small --config rvt-small $J
$P --variant "current:in_hand_rotation_deg=20,20,45" --set "augmentation.in_hand_rotation_deg=[20,20,45]" $J
#   before (49acc0b): as above, in a checkout of that commit with this script copied in:
#   $P --variant before --set training.precision=fp32 $J
# the warm-up sweep at 400 steps (the learning-rate item)
$P --variant "after:warmup=0" --set training.warmup_steps=0
# the 200-step sanity settings (tests/training/test_sanity.py), and with the default 45-degree offsets
$P --ad-hoc --variant "sanity:stride0,lr=1e-2,200steps,batch2,rot15" --train 0 --test 0 --steps 200 --set augmentation.scene=false \
   --set data.frame_stride=0 --set training.lr=1e-2 --set training.batch_size=2 --set "augmentation.in_hand_rotation_deg=[0,0,15]"
$P --ad-hoc --variant "sanity:stride0,lr=1e-2,200steps" --train 0 --test 0 --steps 200 --set augmentation.scene=false \
   --set data.frame_stride=0 --set training.lr=1e-2
# rotation refinement (f1f527f): yaw offsets std 5 deg, and absolute rotation at every stage
$P --variant "current:in_hand_rotation_deg=0,0,15" --set "augmentation.in_hand_rotation_deg=[0,0,15]" $J
$P --variant "current:relative_refinement=false" --set action.relative_refinement=false $J
# the same weights decoded with the circular mean (b75f657; --out of the rows above: /tmp/lp12)
for v in "current" "current:in_hand_rotation_deg=20,20,45" "current:in_hand_rotation_deg=0,0,15"; do
  $P --variant "$v+mean-decoding" --evaluate-run "/tmp/lp12/$v" --act-set action.refinement_rotation_decoding=mean $J
done
# learning rate / warm-up / batch at equal samples (5609b98, two rows at a time, 1 thread each;
# experiments/learning_fixes/results/lr_sweep.json), and the default row's offline curve from its checkpoints
# (kept every 200 steps; this session's rows ran before --keep-every existed and had their
# checkpoints copied aside to outputs/lr_sweep/curve/ while they trained)
.venv/bin/python -m experiments.learning_fixes.lr_sweep --jobs 2
for r in b4-lr3e-3-w400 b4-lr3e-3-w400-seed1; do
  .venv/bin/python -m experiments.learning_fixes.offline_curve --row $r --run outputs/lr_sweep/$r
done
