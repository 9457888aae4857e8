import torch

# These nets are small: one thread is the fastest on a 2-core CPU (see README, "Speed").
torch.set_num_threads(1)
