# The paper's full scale (Zhang et al., CogSci 2016), for a Ray cluster with shared storage: this file
# names the settings that set the scale. The defaults in conf/schema.py hold the paper's stated values
# (learning rates 0.01 / 0.2 / 0.01, SGD, block world, IPE settings) and choices of ours where it states
# none: SGD momentum 0.9 and weight decay 5e-4, a linear warmup and gradient clipping (so that AlexNet's
# 0.2 does not diverge under momentum), left-right mirroring, and here a cosine schedule (README, CNNs).
stimuli:
  n_test: 1000        # Experiment 1 test set
  n_train: 200000     # training pool for the CNNs
  n_boundary: 100     # per visual-instability group (Experiment 3)
  n_transfer: 200     # 3-, 4- and 5-block sets (Experiment 4)
  chunk_size: 1000
physics:
  n_runs: 20
vision:
  steps: 5000
grid:
  sigma: [0.0, 0.05, 0.1, 0.15, 0.2]
  phi: [0, 35, 40, 45, 50]
cnn:
  sizes: [100, 200, 500, 1000, 2000, 5000, 10000, 20000, 200000]   # Experiment 2; five subsets each below 200k
  subsets: 5
  lenet_size: 64
  alexnet_size: 224
  epochs: 10
  min_steps: 2000
  warmup_steps: 500
  lr_schedule: cosine   # the rate decays to 0 over each training (README: LeNet on the 200k pool)
  checkpoint_steps: 500
