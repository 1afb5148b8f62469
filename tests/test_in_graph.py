"""The pieces of the whole-update path (``compile=True``): Adam written as tensor ops, and an MLP
evaluated at given tensors. The updates built from them are checked against the independent
references (tests/test_reference_bcq.py, test_reference_cql.py, test_reference_td3.py,
test_reference_dqn.py), and compiled against eager in the algorithms' own tests."""

from __future__ import annotations

import pytest
import torch

from offshift.algos import common as C
from offshift.nets import VectorizedMLP, member_generators


def _params(dtype: torch.dtype) -> list[torch.nn.Parameter]:
    g = torch.Generator().manual_seed(0)
    # odd sizes: a vectorised body and a scalar tail in every foreach kernel
    return [torch.nn.Parameter(torch.randn(s, generator=g, dtype=dtype)) for s in ((3, 17), (1, 5), (33,))]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_adam_step_is_torch_adam(dtype):
    ours, theirs = _params(dtype), _params(dtype)
    opt_ours = C.adam(ours, 3e-3)
    opt_theirs = C.adam(theirs, 3e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(7):
        grads = [torch.randn(p.shape, generator=g, dtype=dtype) * 10 for p in ours]
        C.adam_step_(C.adam_tensors(opt_ours), grads)
        for p, gr in zip(theirs, grads):
            p.grad = gr.clone()
        opt_theirs.step()
    eps = torch.finfo(dtype).eps  # not bitwise: torch's addcdiv_ kernel may fuse its multiply-add
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b, rtol=4 * eps, atol=eps)
    # the state is torch's own, key for key: a checkpoint resumes on either path
    sa, sb = opt_ours.state_dict()["state"], opt_theirs.state_dict()["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        assert sa[i].keys() == sb[i].keys()
        assert sa[i]["step"].dtype == sb[i]["step"].dtype and sa[i]["step"] == sb[i]["step"] == 7
        for k in ("exp_avg", "exp_avg_sq"):
            torch.testing.assert_close(sa[i][k], sb[i][k], rtol=0, atol=0)


def test_adam_tensors_refuses_what_it_does_not_implement():
    p = [torch.nn.Parameter(torch.zeros(3))]
    for opt in (torch.optim.Adam(p, weight_decay=0.1), torch.optim.Adam(p, amsgrad=True),
                torch.optim.Adam([{"params": p}, {"params": [torch.nn.Parameter(torch.zeros(2))]}])):
        with pytest.raises(ValueError, match="adam_tensors"):
            C.adam_tensors(opt)



def test_adam_tensors_are_kept_until_a_checkpoint_or_new_hyper_parameters_replace_them():
    ours, theirs = _params(torch.float32), _params(torch.float32)
    opt, other = C.adam(ours, 3e-3), C.adam(theirs, 3e-3)
    first = C.adam_tensors(opt)
    assert C.adam_tensors(opt) is first  # built once, not per update
    grads = [torch.ones_like(p) for p in ours]
    C.adam_step_(first, grads)
    C.adam_step_(C.adam_tensors(other), grads)
    C.adam_step_(C.adam_tensors(other), grads)
    opt.load_state_dict(other.state_dict())  # a resumed checkpoint: torch builds new state tensors
    loaded = C.adam_tensors(opt)
    for p, m, v, s in zip(ours, loaded.exp_avgs, loaded.exp_avg_sqs, loaded.steps, strict=True):
        st = opt.state[p]
        assert m is st["exp_avg"] and v is st["exp_avg_sq"] and s is st["step"] and s == 2
    assert [p is q for p, q in zip(loaded.params, ours, strict=True)] == [True] * len(ours)
    opt.param_groups[0]["lr"] = 1e-4
    assert C.adam_tensors(opt).lr == 1e-4

def test_mlp_at_other_tensors_is_the_mlp_with_those_parameters():
    a = VectorizedMLP(4, [8, 8], 2, 3, member_generators(0, 3, shared=False))
    b = VectorizedMLP(4, [8, 8], 2, 3, member_generators(1, 3, shared=False))
    x = torch.randn(3, 5, 4)
    at = a.at(list(b.parameters()))
    assert at.members == 3
    torch.testing.assert_close(C.mlp_forward(at, x), b(x), rtol=0, atol=0)
    torch.testing.assert_close(C.mlp_forward(at, x[1:2], members=slice(1, 2)), b(x)[1:2], rtol=0, atol=0)
    with pytest.raises(AssertionError):
        a.at(list(b.parameters())[:-1])


@pytest.mark.parametrize("out", [1, 3])
def test_compiled_narrow_layer_is_the_plain_product(out: int):
    """Inside a compiled graph a layer with fewer than C.MKL_MIN_COLUMNS outputs runs padded with
    zero columns, and a one-output layer as the row-wise dot product (C.affine): its values and the
    gradients through it are the eager ones to rounding, for every member, including a member slice."""
    mlp = VectorizedMLP(4, [8], out, 3, member_generators(0, 3, shared=False))
    params = [p.detach().clone() for p in mlp.parameters()]
    x = torch.randn(3, 5, 4, generator=torch.Generator().manual_seed(2))

    def loss(ps, x):
        at = mlp.at(ps)
        y = C.mlp_forward(at, x)
        part = C.mlp_forward(at, x[1:2], members=slice(1, 2))
        return (y * torch.arange(1.0, 1.0 + y.numel()).view(y.shape)).sum() + part.square().sum(), y

    def both(ps, x):
        return torch.func.grad(loss, argnums=(0, 1), has_aux=True)(ps, x)

    (g_ps, g_x), y = both(params, x)
    (c_ps, c_x), cy = torch.compile(both, fullgraph=True, dynamic=False)(params, x)
    assert cy.shape == y.shape == (3, 5, out)
    torch.testing.assert_close(cy, y, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(c_x, g_x, rtol=1e-5, atol=1e-6)
    for c, g, p in zip(c_ps, g_ps, params):
        assert c.shape == p.shape
        torch.testing.assert_close(c, g, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("hidden", "x_cols"), [([8], 3), ([], 3), ([8, 8], C.REPEATED_POINTWISE_COLUMNS + 1)])
def test_repeated_input_forward_is_the_concatenated_forward(hidden: list[int], x_cols: int):
    """C.mlp_forward_repeated: eager, the concatenation of each state repeated beside its rows;
    inside a compiled graph (the state's part of the first layer once per state, the rest as
    multiply-adds) the same values to rounding, for every member, with a one-layer MLP and with
    a per-row part too wide for multiply-adds. twin_q at ``repeat`` is twin_q at the repeated rows."""
    g = torch.Generator().manual_seed(5)
    m, b, n, s = 3, 4, 5, 6
    mlp = VectorizedMLP(s + x_cols, hidden, 2, m, member_generators(0, m, shared=False))
    state = torch.randn(1, b, s, generator=g)
    other = torch.randn(m, b * n, x_cols, generator=g)
    rows = state[0].repeat_interleave(n, 0)[None].expand(m, -1, -1)  # [M, B*n, S]: state i at rows i*n..i*n+n-1
    want = C.mlp_forward(mlp, torch.cat([rows, other], -1))
    with torch.no_grad():
        assert torch.equal(C.mlp_forward_repeated(mlp, state, other, n), want)
        got = torch.compile(C.mlp_forward_repeated, fullgraph=True, dynamic=False)(mlp, state, other, n)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
        critic = C.make_twin_critic(s + x_cols, [8], m, seed=0)
        twin = C.twin_q(critic, rows[:1], other)
        assert torch.equal(C.twin_q(critic, state, other, repeat=n), twin)
        got = torch.compile(C.twin_q, fullgraph=True, dynamic=False)(critic, state, other, repeat=n)
        torch.testing.assert_close(got, twin, rtol=1e-5, atol=1e-6)


def test_compiled_narrow_weight_gradient_is_the_plain_product():
    """C.weight_grad_ accumulates x.mT @ g into its first argument; inside a compiled graph a
    gradient of fewer than C.MKL_MIN_COLUMNS columns is taken padded: the eager values to rounding,
    added to what the accumulator held, at one output column and at a wide layer's 20."""
    g = torch.Generator().manual_seed(4)
    for out in (1, 20):
        acc = torch.randn(2, 7, out, generator=g)
        x, grad = torch.randn(2, 300, 7, generator=g), torch.randn(2, 300, out, generator=g)

        def step(acc, x, grad):
            return C.weight_grad_(acc.clone(), x, grad)

        want = acc + x.mT @ grad
        assert torch.equal(step(acc, x, grad), torch.baddbmm(acc, x.mT, grad))  # eager: the plain baddbmm
        got = torch.compile(step, fullgraph=True, dynamic=False)(acc, x, grad)
        assert got.shape == want.shape
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_policy_at_tensors_is_the_policy():
    """TanhGaussianActor.at: the same (mean, clamped log_std) as the module at its own parameters,
    and at other tensors those tensors' values (the gradient reaches them, not the module)."""
    actor = C.TanhGaussianActor(5, 2, (8, 8), 3, seed=0, max_action=2.0)
    obs = torch.randn(3, 4, 5, generator=torch.Generator().manual_seed(1)) * 30  # some log_std clamped
    own = [p.detach().clone().requires_grad_() for p in actor.parameters()]
    for got, want in zip(actor.at(own)(obs), actor(obs), strict=True):
        assert torch.equal(got, want)
    mean, log_std = actor.at(own)(obs)
    (mean.sum() + log_std.sum()).backward()
    assert all(p.grad is not None for p in own) and all(p.grad is None for p in actor.parameters())
    scaled = [2.0 * p.detach() for p in actor.parameters()]
    assert not torch.equal(actor.at(scaled)(obs)[0], actor(obs)[0])
    assert actor.at(own).max_action == 2.0 and actor.at(own).act_dim == 2


def test_a_compiled_graph_caps_its_row_slices():
    """Eager cuts rows into as many cache-sized slices as they need; a compiled graph, which
    unrolls one block of ops per slice, into at most C.GRAPH_MAX_SLICES (larger) ones."""
    cpu = torch.device("cpu")

    def scaled(x):
        return x * C.num_slices(1000, C.CPU_SLICE_BYTES, cpu)

    assert C.num_slices(1000, C.CPU_SLICE_BYTES, cpu) == 1000 > C.GRAPH_MAX_SLICES
    assert C.num_slices(3, C.CPU_SLICE_BYTES // 2, cpu) == 2
    assert torch.compile(scaled, fullgraph=True, dynamic=False)(torch.ones(1)).item() == C.GRAPH_MAX_SLICES


def test_each_compiled_update_keeps_graphs_of_its_own(monkeypatch):
    """C.compile_whole gives every function it compiles a dynamo cache of its own: agents of other
    configurations in one process (a sweep worker's successive jobs) never share the per-code
    recompile limit, which under fullgraph=True would be a hard error once exceeded."""
    monkeypatch.setattr(torch._dynamo.config, "recompile_limit", 1)

    class Scaled:
        def __init__(self, k: float) -> None:
            self.k = k

        @torch.no_grad()
        def step(self, x: torch.Tensor) -> torch.Tensor:
            return x * self.k + 1

    x = torch.ones(3)
    for k in (2.0, 3.0, 5.0):
        assert torch.equal(C.compile_whole(Scaled(k).step)(x), x * k + 1)
