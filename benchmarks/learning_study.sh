#!/usr/bin/env bash
# The issue-10 rows of benchmarks/results/learning_protocol.json, as they were run (each row names
# the commit it ran on in "code"; rows already in the results are skipped, so this resumes).
#   49acc0b (before):  the same script copied into a checkout of that commit, fp32 forced (its
#                      default bf16 is emulated, ~10x slower, on AVX2-only CPUs)
#   55cf43f:           the fixes with uniform in-hand rotation offsets and lr 1e-3 by default
#   d58467d and later: the current defaults (normal offsets, lr 3e-3)
set -u
cd "$(dirname "$0")/.."
P=".venv/bin/python benchmarks/learning_protocol.py"
# current defaults
$P --variant "after:lr=3e-3,normal"
$P --variant "sanity:stride0,lr=1e-2" --train 0 --test 0 --steps 100 --set augmentation.scene=false \
   --set data.frame_stride=0 --set training.lr=1e-2
# one switch back (uniform offsets, as at 55cf43f) and the learning-rate sweep
$P --variant "after:lr=3e-3" --set training.lr=3e-3 --set augmentation.in_hand_rotation_distribution=uniform
$P --variant "after:lr=1e-2" --set training.lr=1e-2 --set augmentation.in_hand_rotation_distribution=uniform
# one switch back each
$P --variant "after:rig.in_hand_frame=gripper" --set rig.in_hand_frame=gripper
$P --variant "after:detach_heatmap_weights=false" --set network.detach_heatmap_weights=false
# not run yet (the next rows of the study)
$P --variant "after:in_hand_rotation_frame=world" --set augmentation.in_hand_rotation_frame=world
$P --variant "after:scene_pivot=workspace,no-recrop" --set augmentation.scene_pivot=workspace --set augmentation.scene_recrop=false
$P --variant "after-rvt" --config rvt-small
$P --variant "after-rvt:learned_positions=off" --config rvt-small --set network.learned_positions=off
