"""weights_version: what the step's caches (prompt KV, ORT graphs, Janus frame tokens) key on."""

import torch
from torch import nn

from mapdream.model.versions import weights_version


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(4, 4), nn.BatchNorm1d(4), nn.Sequential(nn.Linear(4, 2)))


def test_it_is_the_version_sum_of_every_parameter_and_buffer():
    net = _net()
    expected = sum(t._version for t in (*net.parameters(), *net.buffers()))
    assert weights_version(net) == expected
    assert weights_version(net) == weights_version(net)  # reading changes nothing


def test_it_grows_with_every_kind_of_weight_change():
    net = _net()
    seen = [weights_version(net)]
    optimizer = torch.optim.SGD(net.parameters(), lr=0.1)
    net(torch.randn(3, 4)).sum().backward()  # train mode: BatchNorm's running stats move
    seen.append(weights_version(net))
    optimizer.step()
    seen.append(weights_version(net))
    net.load_state_dict(_net().state_dict())
    seen.append(weights_version(net))
    with torch.no_grad():
        net[2][0].bias.add_(1.0)  # a nested submodule's tensor
    seen.append(weights_version(net))
    assert seen == sorted(set(seen)), seen  # strictly growing


def test_a_replaced_parameter_or_submodule_is_read_afresh():
    net = _net()

    def reference() -> int:
        return sum(t._version for t in (*net.parameters(), *net.buffers()))

    weights_version(net)  # nothing is cached between calls: the next reads the new tensors
    fresh = nn.Parameter(torch.zeros(2))
    with torch.no_grad():
        for _ in range(5):
            fresh.add_(1.0)
    net[2][0].bias = fresh  # a new tensor object with its own counter (5)
    assert weights_version(net) == reference()
    net[2] = nn.Identity()  # a submodule gone: its tensors no longer count
    assert weights_version(net) == reference()


def test_several_modules_sum_and_none_submodules_are_skipped():
    a, b = _net(), _net()
    a.register_module("absent", None)
    assert weights_version(a, b) == weights_version(a) + weights_version(b)
