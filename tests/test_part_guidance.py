"""Guidance per condition part (gf.guidance.parts): the nested formula against answers written by hand on a toy net
with two parts, its telescoping to CFG, parsing and labels, the net contract's errors, and the counts."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from gf.guidance import PartGuidance, counting_forwards, guided_velocity, parse_guidance
from gf.guidance.field import GuidedField
from gf.guidance.schedules import guidance_label
from gf.sampling import SampleSpec


class _TwoParts(nn.Module):
    """u(t, x | a, b) = x + A[a] + B * b with a dropped to row 2 (its null) and b to 0; the null condition drops both.
    ``cond = {"a": (B,) long, "b": (B,) float, "drop_a": (B,) bool, "drop_b": (B,) bool}``."""

    condition_parts = ("a", "b")

    def __init__(self) -> None:
        super().__init__()
        self.A = nn.Parameter(torch.tensor([[1.0, 0.0], [0.0, 3.0], [-5.0, -5.0]]))
        self.B = nn.Parameter(torch.tensor([0.5, -2.0]))
        self.calls = []

    def drop_condition(self, cond, parts):
        unknown = set(parts) - set(self.condition_parts)
        if unknown:
            raise ValueError(f"unknown parts {unknown}")
        out = dict(cond)
        n = cond["a"].shape[0]
        for p in self.condition_parts:
            key = f"drop_{p}"
            out[key] = cond.get(key, torch.zeros(n, dtype=torch.bool)) | (p in parts)
        return out

    def forward(self, t, x, cond=None, null_mask=None):
        self.calls.append(x.shape[0])
        n = x.shape[0]
        if cond is None:
            return x + self.A[2]
        da = cond.get("drop_a", torch.zeros(n, dtype=torch.bool))
        db = cond.get("drop_b", torch.zeros(n, dtype=torch.bool))
        if null_mask is not None:
            da, db = da | null_mask, db | null_mask
        a = torch.where(da, torch.full_like(cond["a"], 2), cond["a"])
        b = torch.where(db, torch.zeros_like(cond["b"]), cond["b"])
        return x + self.A[a] + self.B * b[:, None]


def _cond():
    return {"a": torch.tensor([0, 1, 0]), "b": torch.tensor([1.0, 2.0, -1.0])}


def _by_hand(net, x, cond, wa, wb):
    """u(null, null) + wa [u(a, null) - u(null, null)] + wb [u(a, b) - u(a, null)], term by term."""
    A, B = net.A.detach(), net.B.detach()
    u00 = x + A[2]
    u10 = x + A[cond["a"]]
    u11 = u10 + B * cond["b"][:, None]
    return u00 + wa * (u10 - u00) + wb * (u11 - u10)


@pytest.mark.parametrize("wa,wb", [(2.0, 1.5), (1.0, 3.0), (3.0, 1.0), (0.0, 2.0), (2.5, 2.5)])
def test_nested_formula(wa, wb):
    net = _TwoParts()
    x = torch.randn(3, 2)
    g = PartGuidance((("a", wa), ("b", wb)))
    with torch.no_grad(), counting_forwards() as n:
        got = guided_velocity(net, torch.tensor(0.3), x, _cond(), g)
    torch.testing.assert_close(got, _by_hand(net, x, _cond(), wa, wb))
    assert n[0] == 1 and net.calls == [9]  # one (K + 1) B forward
    torch.testing.assert_close(GuidedField(net, _cond(), g)(torch.tensor(0.3), x).detach(), got)


def test_equal_weights_are_cfg_with_both_parts_dropped():
    net = _TwoParts()
    x = torch.randn(3, 2)
    with torch.no_grad():
        parts = guided_velocity(net, torch.tensor(0.5), x, _cond(), parse_guidance("parts:a=2.5:b=2.5"))
        cfg = guided_velocity(net, torch.tensor(0.5), x, _cond(), 2.5)
    torch.testing.assert_close(parts, cfg)


def test_the_order_is_the_nesting_order():
    net = _TwoParts()
    x = torch.randn(3, 2)
    c = _cond()
    with torch.no_grad():
        got = guided_velocity(net, torch.tensor(0.5), x, c, parse_guidance("parts:b=2:a=1"))
    A, B = net.A.detach(), net.B.detach()
    u00, u01 = x + A[2], x + A[2] + B * c["b"][:, None]
    u11 = x + A[c["a"]] + B * c["b"][:, None]
    torch.testing.assert_close(got, u00 + 2 * (u01 - u00) + 1 * (u11 - u01))


def test_one_named_part_keeps_the_other():
    net = _TwoParts()
    x = torch.randn(3, 2)
    c = _cond()
    with torch.no_grad():
        got = guided_velocity(net, torch.tensor(0.5), x, c, parse_guidance("parts:a=3"))
    A, B = net.A.detach(), net.B.detach()
    u01 = x + A[2] + B * c["b"][:, None]  # a dropped, b kept
    u11 = x + A[c["a"]] + B * c["b"][:, None]
    torch.testing.assert_close(got, u01 + 3 * (u11 - u01))


def test_all_ones_is_the_conditional_field_in_one_forward():
    net = _TwoParts()
    x = torch.randn(3, 2)
    with torch.no_grad(), counting_forwards() as n:
        got = guided_velocity(net, torch.tensor(0.5), x, _cond(), parse_guidance("parts:a=1:b=1"))
    torch.testing.assert_close(got, net(0.5, x, _cond()).detach())
    assert n[0] == 1 and net.calls[0] == 3


def test_parse_label_and_spec_round_trip():
    g = parse_guidance("parts:text=2:prompt=1.5")
    assert isinstance(g, PartGuidance) and g.weights == (("text", 2.0), ("prompt", 1.5))
    assert guidance_label(g) == "parts:text=2:prompt=1.5" and parse_guidance(guidance_label(g)) == g
    spec = SampleSpec(solver="euler", steps=4, guidance="parts:text=2:prompt=1.5")
    assert spec.fields()["guidance"] == "parts:text=2:prompt=1.5"
    assert spec.tag() != SampleSpec(solver="euler", steps=4, guidance="parts:text=2:prompt=1.25").tag()


@pytest.mark.parametrize("text,match", [
    ("parts:", "PART=WEIGHT"), ("parts:text", "PART=WEIGHT"), ("parts:text=x", "must be a number"),
    ("parts:text=1:text=2", "twice"), ("parts:text=nan", "finite"), ("parts:=2", "identifier"),
])
def test_bad_specs_are_refused(text, match):
    with pytest.raises(ValueError, match=match):
        parse_guidance(text)


def test_a_net_without_parts_or_an_unknown_part_is_refused():
    class Plain(nn.Module):
        def forward(self, t, x, cond=None, null_mask=None):
            return x

    with pytest.raises(ValueError, match="needs a net with condition parts"):
        guided_velocity(Plain(), torch.tensor(0.5), torch.randn(2, 2), torch.tensor([0, 1]), parse_guidance("parts:a=2"))
    with pytest.raises(ValueError, match=r"names \['c'\].*condition parts are \['a', 'b'\]"):
        guided_velocity(_TwoParts(), torch.tensor(0.5), torch.randn(3, 2), _cond(), parse_guidance("parts:a=2:c=1"))


def test_sampling_through_the_module_counts_one_nfe_per_step():
    from gf.module import GuidedFlowModule

    net = _TwoParts()
    m = GuidedFlowModule(net=net, p_uncond=0.0, data_shape=(2,))
    x0 = torch.randn(3, 2)
    out = m.sample(cond=_cond(), x0=x0, spec=SampleSpec(solver="euler", steps=4, guidance="parts:a=2:b=3"))
    assert m.last_nfe == 4 and m.last_forwards == 4
    # four Euler steps of the guided field written by hand
    x = x0.clone()
    with torch.no_grad():
        for _ in range(4):
            x = x + 0.25 * _by_hand(net, x, _cond(), 2.0, 3.0)
    torch.testing.assert_close(out, x)
