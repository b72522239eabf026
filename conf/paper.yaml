# The paper's full scale (Zhang et al., CogSci 2016). The defaults in conf/config.py already are the
# paper's values; this file names the ones that set the scale, for a Ray cluster with shared storage.
stimuli:
  n_test: 1000        # Experiment 1 test set
  n_train: 200000     # training pool for the CNNs
  n_boundary: 100     # per visual-instability group (Experiment 3)
  n_transfer: 200     # 3- and 5-block sets (Experiment 4)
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
