"""Torsos, the MLP builder and QNetwork in all its flag combinations."""

import itertools

import pytest
import torch
from torch import nn

from rlteach.errors import RLTeachError
from rlteach.nets import MLPTorso, NatureCNN, NoisyLinear, QNetwork, mlp

N_ACTIONS = 6
N_ATOMS = 11
COMBOS = list(itertools.product([False, True], repeat=3))


def _torso(kind):
    if kind == "cnn":
        return NatureCNN(4), torch.randint(0, 256, (2, 4, 84, 84)).byte()
    return MLPTorso(8, hidden=(32, 16)), torch.randn(3, 8)


def _net(kind, dueling, noisy, distributional, seed=0):
    torch.manual_seed(seed)
    torso, obs = _torso(kind)
    net = QNetwork(
        torso,
        N_ACTIONS,
        hidden=64,
        dueling=dueling,
        noisy=noisy,
        n_atoms=N_ATOMS if distributional else 1,
    )
    return net, obs


def test_mlp_layers():
    net = mlp(4, 2, (8, 16), activation=nn.Tanh)
    kinds = [type(m) for m in net]
    assert kinds == [nn.Linear, nn.Tanh, nn.Linear, nn.Tanh, nn.Linear]
    assert net(torch.randn(5, 4)).shape == (5, 2)
    assert len(mlp(4, 2, ())) == 1


def test_mlp_custom_linear_and_bad_sizes():
    net = mlp(4, 2, (8,), linear=NoisyLinear)
    assert sum(isinstance(m, NoisyLinear) for m in net) == 2
    with pytest.raises(RLTeachError, match="positive"):
        mlp(4, 0, (8,))


def test_nature_cnn_shape_and_scaling():
    torch.manual_seed(0)
    cnn = NatureCNN(4)
    assert cnn.out_features == 3136
    obs = torch.randint(0, 256, (2, 4, 84, 84), dtype=torch.uint8)
    out = cnn(obs)
    assert out.shape == (2, 3136) and out.dtype == torch.float32
    # the 1/255 scaling happens inside: float pixels give the same features
    torch.testing.assert_close(cnn(obs.float()), out)
    torch.testing.assert_close(cnn.convs(obs.float() / 255), out)
    convs = [m for m in cnn.convs if isinstance(m, nn.Conv2d)]
    assert [c.out_channels for c in convs] == [32, 64, 64]
    assert [c.kernel_size for c in convs] == [(8, 8), (4, 4), (3, 3)]
    assert [c.stride for c in convs] == [(4, 4), (2, 2), (1, 1)]


def test_nature_cnn_normal_init():
    torch.manual_seed(0)
    cnn = NatureCNN(4, init="normal")
    for conv in (m for m in cnn.convs if isinstance(m, nn.Conv2d)):
        fan_in = conv.weight[0].numel()
        std = conv.weight.std().item()
        assert abs(std - (2 / fan_in) ** 0.5) < 0.1 * (2 / fan_in) ** 0.5
        assert torch.all(conv.bias == 0)
    default = NatureCNN(4, init="uniform")
    first = next(m for m in default.convs if isinstance(m, nn.Conv2d))
    # PyTorch's default: kaiming-uniform(a=sqrt 5), bound 1/sqrt(fan_in)
    bound = 1 / first.weight[0].numel() ** 0.5
    assert first.weight.abs().max() <= bound
    assert first.bias.abs().max() <= bound and first.bias.abs().sum() > 0


def test_nature_cnn_unknown_init():
    with pytest.raises(RLTeachError, match="unknown init 'xavier'"):
        NatureCNN(4, init="xavier")


def test_mlp_torso():
    torso = MLPTorso(5, hidden=(7, 9))
    assert torso.out_features == 9
    out = torso(torch.randn(4, 5, dtype=torch.float64))
    assert out.shape == (4, 9) and torch.all(out >= 0)


@pytest.mark.parametrize("kind", ["cnn", "mlp"])
@pytest.mark.parametrize("dueling,noisy,distributional", COMBOS)
def test_qnetwork_shapes_and_gradients(kind, dueling, noisy, distributional):
    net, obs = _net(kind, dueling, noisy, distributional)
    out = net(obs)
    batch = obs.shape[0]
    expected = (batch, N_ACTIONS) + ((N_ATOMS,) if distributional else ())
    assert out.shape == expected
    has_noisy = any(isinstance(m, NoisyLinear) for m in net.modules())
    assert has_noisy == noisy
    # a random weighting: sum(Q) would give the advantage stream no gradient
    (out * torch.randn_like(out)).sum().backward()
    for name, param in net.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name
    support = torch.linspace(-10, 10, N_ATOMS) if distributional else None
    q = net.q_values(obs, support)
    assert q.shape == (batch, N_ACTIONS)


def test_qnetwork_q_values_is_expectation():
    net, obs = _net("mlp", dueling=True, noisy=False, distributional=True)
    support = torch.linspace(-10, 10, N_ATOMS)
    logits = net(obs)
    probs = torch.softmax(logits, dim=-1)
    expected = torch.einsum("ban,n->ba", probs, support)
    torch.testing.assert_close(net.q_values(obs, support), expected)
    with pytest.raises(RLTeachError, match="support"):
        net.q_values(obs)


def test_qnetwork_dueling_on_logits():
    net, obs = _net("mlp", dueling=True, noisy=False, distributional=True)
    features = net.torso(obs)
    value = net.value(features).view(-1, 1, N_ATOMS)
    advantage = net.advantage(features).view(-1, N_ACTIONS, N_ATOMS)
    expected = value + advantage - advantage.mean(1, keepdim=True)
    torch.testing.assert_close(net(obs), expected)


@pytest.mark.parametrize("kind", ["cnn", "mlp"])
def test_qnetwork_noisy_eval_deterministic(kind):
    net, obs = _net(kind, dueling=True, noisy=True, distributional=False)
    net.train()
    before = net(obs)
    net.reset_noise()
    after = net(obs)
    assert not torch.allclose(before, after)
    net.eval()
    first = net(obs)
    net.reset_noise()
    torch.testing.assert_close(net(obs), first)


def test_qnetwork_reset_noise_generator_reproducible():
    net, obs = _net("mlp", dueling=False, noisy=True, distributional=False)
    net.reset_noise(torch.Generator().manual_seed(3))
    first = net(obs)
    net.reset_noise()
    net.reset_noise(torch.Generator().manual_seed(3))
    torch.testing.assert_close(net(obs), first)


def test_qnetwork_reset_noise_noop_without_noise():
    net, obs = _net("mlp", dueling=False, noisy=False, distributional=False)
    before = net(obs)
    net.reset_noise()
    torch.testing.assert_close(net(obs), before)


def test_qnetwork_seed_architecture():
    net = QNetwork(NatureCNN(4), 6, hidden=512, dueling=True)
    assert [m.out_features for m in net.value if hasattr(m, "weight")] == [
        512,
        1,
    ]
    assert [m.out_features for m in net.advantage if hasattr(m, "weight")] == [
        512,
        6,
    ]
    assert net.value[0].in_features == 3136


def test_qnetwork_bad_torso():
    with pytest.raises(RLTeachError, match="out_features"):
        QNetwork(nn.ReLU(), 2)


def test_sample_action_is_forwards_action_without_log_prob():
    from rlteach.nets.gaussian import SquashedGaussianPolicy

    torch.manual_seed(0)
    policy = SquashedGaussianPolicy(5, 3, (16, 16))
    obs = torch.randn(7, 5)
    for deterministic in (False, True):
        torch.manual_seed(1)
        action, _ = policy(obs, deterministic=deterministic)
        torch.manual_seed(1)
        assert torch.equal(policy.sample_action(obs, deterministic), action)
    torch.manual_seed(2)
    a = policy.sample_action(obs)
    assert not torch.equal(a, policy.sample_action(obs))  # fresh noise


def test_training_mode_switches_and_restores():
    from rlteach.nets.modes import training_mode

    net = torch.nn.Sequential(NoisyLinear(3, 4), torch.nn.ReLU())
    x = torch.randn(2, 3)
    with training_mode(net, False):
        assert not net.training and not net[0].training
        assert torch.equal(net(x), net(x))  # mean weights, no noise
    assert net.training and net[0].training
    net.eval()
    with pytest.raises(ValueError), training_mode(net, True):
        assert net.training
        raise ValueError  # restored on the way out of an error too
    assert not net.training and not net[0].training


def test_frozen_blocks_parameter_gradients_but_not_input_gradients():
    from rlteach.nets.modes import frozen

    critic = torch.nn.Linear(3, 1)
    action = torch.randn(4, 3, requires_grad=True)
    with frozen(list(critic.parameters())):
        critic(action).sum().backward()
        assert not critic.weight.requires_grad
    assert critic.weight.grad is None and critic.bias.grad is None
    assert action.grad is not None and action.grad.abs().sum() > 0
    assert all(p.requires_grad for p in critic.parameters())
