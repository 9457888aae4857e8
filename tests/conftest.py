import signal

import pytest
import torch

# These nets are small: one thread is the fastest on a 2-core CPU (see README, "Speed").
torch.set_num_threads(1)

# A test run started in the background of a shell without job control (`python -m pytest &`,
# a script's `&`) starts with Ctrl-C ignored, and so would every `man` process it starts: the
# tests that stop a run with Ctrl-C would find it never stopped (or, worse, pass without having
# stopped it). Ctrl-C is Python's own here, as in a terminal.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True)
def denormals_kept():
    """``man train`` flushes denormal floats to zero for the rest of its process; here each test
    starts without, whatever ran before it in this worker."""
    torch.set_flush_denormal(False)
    yield
    torch.set_flush_denormal(False)
