#!/usr/bin/env bash
# The issue-10 learning study on the fixed protocol (benchmarks/learning_protocol.py): the current
# defaults, then one switch back at a time, the RVT baseline, and the learning-rate sweep. Each
# row lands in benchmarks/results/learning_protocol.json as it finishes; rows already there are
# skipped, so the study resumes where it stopped. The "before" rows come from running the same
# script at commit 49acc0b (see the README).
set -u
cd "$(dirname "$0")/.."
P=".venv/bin/python benchmarks/learning_protocol.py"
$P --variant sanity-episode0 --train 0 --test 0 --steps 100 --set augmentation.scene=false
$P --variant after
$P --variant after:rig.in_hand_frame=gripper --set rig.in_hand_frame=gripper
$P --variant after:in_hand_rotation_frame=world --set augmentation.in_hand_rotation_frame=world
$P --variant after-rvt --config rvt-small
$P --variant after:detach_heatmap_weights=false --set network.detach_heatmap_weights=false
$P --variant after:scene_pivot=workspace,no-recrop --set augmentation.scene_pivot=workspace --set augmentation.scene_recrop=false
$P --variant after:lr=3e-3 --set training.lr=3e-3
$P --variant after:lr=3e-4 --set training.lr=3e-4
