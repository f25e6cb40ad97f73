# @package _global_
# Phase 2 on the quadruple tank: `python -m psvrl.train finetune=qt_servo` fine-tunes the shipped
# policy (psvrl/pretrained/qt_servo.pt, DAgger from the MPC) by A2C, with the settings the
# fine-tuning ablation chose by its stated rule (docs/design.md, "Fine-tuning defaults"): a setting
# is on where it raised the best validation return over the starting policy's on every seed it
# was run with, and judged by validation only (never by the held-out or process-shift sets).
# Kept: the per-copy plant spread (task.param_spread=0.15, the DAgger run's; three seeds), A2C at
# the default learning rate with its critic warm-up, 4,000,000 frames (a 10 M run's validation
# peaked at 3.8 M). Left off: the anchor, PPO, lr 3e-4, no warm-up (each lowered it, or did on one
# seed). The model keys are the shipped policy's (its actor must load).
defaults:
  - override /model: tanh

init_policy: pretrained
model:
  actor_hidden: [128, 128]
  head: move
  critic_activation: sigmoid
task:
  observation: voltages_integral_disturbance
  param_spread: 0.15
collector:
  total_frames: 4000000
