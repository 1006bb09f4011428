"""The trainer's exponential moving average of the weights (TrainConfig.ema_decay)."""

import pytest
import torch
from diffusers.training_utils import EMAModel

from dwamlib.model.checkpoint import CheckpointError
from dwamlib.train.trainer import ParameterEMA, TrainConfig, Trainer


def toy():
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Tanh(), torch.nn.Linear(4, 2))


def regression_loss(net):
    def loss_fn(step, micro, rank, world):
        g = torch.Generator().manual_seed(step)
        x = torch.randn(8, 3, generator=g)
        y = torch.stack([x[:, 0] - x[:, 1], x[:, 2]], 1)
        return {"loss": ((net(x) - y) ** 2).mean()}

    return loss_fn


def cfg(steps, **kw):
    base = dict(steps=steps, lr=5e-2, warmup=1, ckpt_every=100, log_every=1, progress=False)
    return TrainConfig(**(base | kw))


def test_the_average_matches_diffusers_ema_model():
    net = toy()
    params = list(net.parameters())
    ours, theirs = ParameterEMA(params, 0.9), EMAModel(params, decay=0.9)
    opt = torch.optim.SGD(params, lr=0.1)
    loss_fn = regression_loss(net)
    for step in range(90):  # past the ramp n / (n + 9), into the cap 0.9
        opt.zero_grad()
        loss_fn(step, 0, 0, 1)["loss"].backward()
        opt.step()
        ours.update(params)
        theirs.step(params)
    assert int(ours.updates) == 90 and ours.current_decay() == 0.9
    for a, b in zip(ours.shadows(), theirs.shadow_params, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    assert not torch.equal(ours.shadows()[0], params[0])  # an average, not the last weights


def trainer(run, net, config, **kw):
    """The generic trainer on ``net``'s regression."""
    return Trainer(
        run, config, {"net": net}, [{"params": list(net.parameters())}], regression_loss(net), **kw
    )


def test_a_run_hands_on_the_average_of_its_steps(tmp_path):
    net = toy()
    params = list(net.parameters())
    seen = []
    t = trainer(
        tmp_path / "r",
        net,
        cfg(12, ema_decay=0.8),
        on_step=lambda step, logged: seen.append([p.detach().clone() for p in params]),
    )
    t.fit()
    mean = [p.clone() for p in seen[0]]  # update 1 takes the weights whole
    for n, weights in enumerate(seen[1:], start=2):
        d = min(0.8, n / (n + 9))
        mean = [d * m + (1 - d) * w for m, w in zip(mean, weights, strict=True)]
    for p, m, last in zip(params, mean, seen[-1], strict=True):
        torch.testing.assert_close(p.detach(), m, rtol=0, atol=1e-6)
        assert not torch.allclose(p.detach(), last)
    assert t.meta["ema_decay"] == 0.8


def test_an_interrupted_run_with_an_average_resumes_identically(tmp_path):
    whole = toy()
    trainer(tmp_path / "a", whole, cfg(8, ema_decay=0.7, ckpt_every=4)).fit()

    class Killed(Exception):
        pass

    def kill_at_6(step, logged):
        if step == 6:
            raise Killed

    with pytest.raises(Killed):
        trainer(tmp_path / "b", toy(), cfg(8, ema_decay=0.7, ckpt_every=4), on_step=kill_at_6).fit()
    resumed = toy()  # a new process: the weights and the average come back from step 4
    t = trainer(tmp_path / "b", resumed, cfg(8, ema_decay=0.7, ckpt_every=4))
    t.fit()
    assert t.resumed_from.name == "step_0000004"
    for k, v in whole.state_dict().items():
        assert torch.equal(resumed.state_dict()[k], v), k


def test_an_average_and_its_absence_are_two_runs(tmp_path):
    trainer(tmp_path / "r", toy(), cfg(2)).fit()
    with pytest.raises(CheckpointError, match="ema_decay"):
        trainer(tmp_path / "r", toy(), cfg(4, ema_decay=0.9)).fit()


@pytest.mark.parametrize("bad", [-0.1, 1.0, 1.5])
def test_a_decay_outside_its_range_is_refused(bad):
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=bad)
