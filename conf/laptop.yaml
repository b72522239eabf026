# The default: the same code paths as the paper profile, smaller numbers, minutes on two cores.
stimuli:
  n_test: 50          # 4 grids x 25 cells x 50 scenes x 10 runs: Experiment 1 in under 10 min on 2 cores
  n_train: 2000
  n_boundary: 20
  n_transfer: 40
  chunk_size: 250
physics:
  n_runs: 10          # the paper's 20 in profile=paper
vision:
  steps: 5000
grid:
  sigma: [0.0, 0.05, 0.1, 0.15, 0.2]
  phi: [0, 35, 40, 45, 50]
cnn:                  # Experiment 2 at laptop scale: 10 trainings (+ pretrained AlexNet when weights are given)
  sizes: [100, 1000, 2000]  # 1,000: a size the paper's Tables 2 and 3 report
  subsets: 2
  alexnet_size: 64
  batch_size: 32
  epochs: 5
  min_steps: 80
  warmup_steps: 50
  checkpoint_steps: 100
