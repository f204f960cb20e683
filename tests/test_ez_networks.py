"""EfficientZero networks: sizes, zero-initialised heads, FICC weights loading 1:1, the action map."""

from __future__ import annotations

import torch

from ficc_zoo.config import FICCConfig
from ficc_zoo.ez.config import EZConfig
from ficc_zoo.ez.networks import EZNetwork, count_parameters
from ficc_zoo.model import FICCModel


def test_reference_size_and_zero_heads() -> None:
    net = EZNetwork(EZConfig.preset("atari100k"), 18)
    # The reference network has about 8.4 M parameters for 18 actions.
    assert 8.2e6 < count_parameters(net) < 8.6e6
    net.eval()
    out = net.initial(torch.zeros(2, 12, 96, 96, dtype=torch.uint8))
    assert out.hidden.shape == (2, 64, 6, 6)
    assert torch.allclose(out.value, torch.zeros(2), atol=1e-4) and torch.all(out.policy_logits == 0)
    step = net.recurrent(out.hidden, net.initial_lstm(2), torch.tensor([0, 17]))
    assert step.value_prefix_logits.shape == (2, 601)


def test_ficc_representation_and_dynamics_load_unchanged() -> None:
    torch.manual_seed(0)
    fcfg = FICCConfig.preset("tiny")
    ficc = FICCModel(fcfg).eval()
    net = EZNetwork(EZConfig.preset("tiny", ficc=fcfg), 4, fcfg.num_codes, fcfg.code_dim)
    loaded = net.load_ficc(ficc.state_dict())
    assert loaded and all(k.startswith(("representation.", "dynamics.")) for k in loaded)
    assert set(net.pretrained_parameter_names()) <= set(loaded)
    net.eval()
    obs = torch.randint(0, 255, (3, 4, 64, 64), dtype=torch.uint8)
    with torch.no_grad():
        state = ficc.encode(obs)
        assert torch.equal(net.represent(obs), state)
        net.set_action_map({0: 7, 1: 3, 2: 11, 3: 0})
        actions = torch.tensor([0, 1, 3])
        expected = ficc.predict(state, ficc.embedding(torch.tensor([7, 3, 0])))
        got = net.dynamics(state, net.action_input(actions, state))
        assert torch.equal(got, expected)
    # The codebook is a buffer: no optimiser can change it.
    assert "action_codebook" not in dict(net.named_parameters())


def test_scratch_action_plane_is_a_over_num_actions() -> None:
    net = EZNetwork(EZConfig.preset("tiny"), 4)
    planes = net.action_input(torch.tensor([0, 2]), torch.zeros(2, 32, 4, 4))
    assert planes.shape == (2, 1, 4, 4)
    assert torch.all(planes[0] == 0) and torch.all(planes[1] == 0.5)
