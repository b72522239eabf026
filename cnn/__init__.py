"""The memory-based models: LeNet and AlexNet, their data loading and training (plain PyTorch)."""
