import os

import pytest
import torch

from bera.sim.scene import new_client

# The suite must pass whatever the thread count: BERA_TORCH_THREADS=1 (or 2) pins torch's
# intra-op threads for an audit run (see .ci/run); unset, torch picks its own.
if os.environ.get("BERA_TORCH_THREADS"):
    torch.set_num_threads(int(os.environ["BERA_TORCH_THREADS"]))


@pytest.fixture(scope="module")
def client():
    c = new_client()
    yield c
    c.disconnect()


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models run fastest on one thread on a shared machine (nothing asserted depends on it);
    an audit run's BERA_TORCH_THREADS is left as it is."""
    old = torch.get_num_threads()
    if not os.environ.get("BERA_TORCH_THREADS"):
        torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def embedded():
    """The embedded default policy and its metadata (models/default/policy), on one thread."""
    from bera.policies.checkpoint import load_policy

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    yield load_policy(os.path.join(root, "models", "default", "policy"))
    torch.set_num_threads(old)
