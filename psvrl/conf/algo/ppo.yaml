# PPO's clipped surrogate (Schulman et al. 2017; TorchRL's ClipPPOLoss) in place of A2C's
# policy gradient, everything else as conf/algo/a2c.yaml (the advantage estimate and its
# normalisation, the critic, loss terms, groups, collectors, resume). clip_epsilon, epochs and
# num_minibatches are the paper's and CleanRL's common settings, not tuned here. With another
# algo preset: `algo=coerced algo.objective=ppo algo.epochs=4 algo.num_minibatches=4`.
# Typed by AlgoConfig.
defaults:
  - a2c
  - _self_

name: ppo
objective: ppo
clip_epsilon: 0.2
epochs: 4
num_minibatches: 4
