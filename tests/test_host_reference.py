"""The host policies' default path is frozen: policies built before the visual selector and
per-position flow times existed give the same chunks and losses, bit for bit.

The references in tests/data/host_reference.safetensors were computed by this module's
`reference_outputs` with the code as it was before those options were added:

    python tests/test_host_reference.py

rewrites them (only ever do that on purpose: the file is what the code is held to). Each entry
is the output of one policy on one fixed synthetic batch and fixed noise, on one torch thread.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from policy_batches import random_batch, small_config
from safetensors.torch import load_file, save_file

from policies.flow_matching import FlowMatchingPolicy
from policies.legato import LegatoConfig, LegatoPolicy
from policies.rtc import RTCConfig, RTCSampler

pytestmark = pytest.mark.usefixtures("one_thread")

REFERENCE = Path(__file__).resolve().parent / "data" / "host_reference.safetensors"
def _small_policies() -> dict[str, object]:
    """The seeded small hosts: flow matching, Legato and RTC around the flow-matching one."""
    torch.manual_seed(0)
    flow = FlowMatchingPolicy(small_config())
    torch.manual_seed(1)
    legato = LegatoPolicy(LegatoConfig(flow=small_config(), max_delay=4, max_ramp=3, ramp=2))
    return {"flow-matching": flow, "legato": legato, "rtc": RTCSampler(flow, RTCConfig(execution_horizon=4))}


def _chunk(policy, flow_config, seed: int) -> torch.Tensor:
    """The chunk (B, H, d_a) of `policy` on random_batch(seed) with noise drawn from seed + 1."""
    batch = random_batch(flow_config, batch_size=3, seed=seed)
    noise = torch.randn(3, flow_config.H, flow_config.d_a, generator=torch.Generator().manual_seed(seed + 1))
    with torch.no_grad():
        return policy.sample(policy.condition(batch), noise=noise)


def _flow_config(policy):
    host = policy.host if isinstance(policy, RTCSampler) else policy
    return host.config.flow if isinstance(host, LegatoPolicy) else host.config


def reference_outputs() -> dict[str, torch.Tensor]:
    """Chunks and losses of the small seeded hosts, by name."""
    out = {}
    for kind, policy in _small_policies().items():
        config = _flow_config(policy)
        out[f"small/{kind}/chunk"] = _chunk(policy, config, seed=10)
        batch = random_batch(config, batch_size=3, seed=11)
        with torch.no_grad():
            out[f"small/{kind}/loss"] = policy.loss(batch, generator=torch.Generator().manual_seed(12))
    return out


@pytest.fixture(scope="module")
def reference() -> dict[str, torch.Tensor]:
    return load_file(REFERENCE)


@pytest.mark.parametrize("kind", ["flow-matching", "legato", "rtc"])
def test_small_seeded_hosts_are_bit_identical_to_the_reference(reference, kind):
    policy = _small_policies()[kind]
    config = _flow_config(policy)
    assert torch.equal(_chunk(policy, config, seed=10), reference[f"small/{kind}/chunk"])
    batch = random_batch(config, batch_size=3, seed=11)
    with torch.no_grad():
        loss = policy.loss(batch, generator=torch.Generator().manual_seed(12))
    assert torch.equal(loss, reference[f"small/{kind}/loss"])


if __name__ == "__main__":
    torch.set_num_threads(1)
    REFERENCE.parent.mkdir(exist_ok=True)
    save_file({k: v.contiguous() for k, v in reference_outputs().items()}, REFERENCE)
    print(f"wrote {REFERENCE}")
