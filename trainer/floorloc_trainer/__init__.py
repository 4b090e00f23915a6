"""floorloc trainer: the SLoFT reference model, synthetic world, training, export and evaluation."""
