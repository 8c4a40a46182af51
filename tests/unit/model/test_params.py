"""Paper-form and normalized parameters (seed eq. 1; docs/science.md#the-normalized-identifiable-form)."""

import math

import numpy as np
import pytest

from piezod.errors import ParameterError
from piezod.model import BoucWenParams, NormalizedParams, simulate

LAB = dict(alpha=0.7, k=18.0, D=1.0, A=1.0, beta=0.12, gamma=0.08, n=1.0)
# docs/science.md#the-equivalence-family, first of the three equivalent sets (given exactly)
SET1 = BoucWenParams(alpha=0.3, k=2.0, D=1.5, A=1.2, beta=0.7, gamma=0.2, n=1.7)
# ... and the other two as printed (rounded to 3-4 digits) with their (A, D)
PRINTED = [
    dict(alpha=0.641, k=0.936, D=0.4, A=5.0, beta=0.02725, gamma=0.00779, n=1.7),
    dict(alpha=0.0345, k=17.4, D=3.0, A=0.1, beta=12.95, gamma=3.70, n=1.7),
]


@pytest.mark.parametrize(
    ("field", "value", "constraint"),
    [
        ("n", 0.5, "n >= 1"),
        ("D", 0.0, "D > 0"),
        ("D", -1.0, "D > 0"),
        ("k", -2.0, "k > 0"),
        ("alpha", 0.0, "0 < alpha < 1"),
        ("alpha", 1.0, "0 < alpha < 1"),
        ("beta", -0.08, "beta + gamma != 0"),
        ("A", math.nan, "finite"),
        ("gamma", math.inf, "finite"),
    ],
)
def test_out_of_domain_parameter_is_named_with_its_constraint(field, value, constraint):
    with pytest.raises(ParameterError) as err:
        BoucWenParams(**{**LAB, field: value})
    assert constraint in str(err.value)
    assert err.value.parameter.startswith(field)


def test_paper_to_normalized_to_paper_round_trip():
    q = SET1.normalized()
    for A, D in [(1.0, 1.0), (5.0, 0.4), (0.1, 3.0), (1.2, 1.5)]:
        back = q.paper(A=A, D=D)
        assert back.A == A and back.D == D
        np.testing.assert_allclose(list(back.normalized().as_dict().values()),
                                   list(q.as_dict().values()), rtol=1e-12)
    # (A, D) of SET1 itself returns SET1
    np.testing.assert_allclose(q.paper(A=1.2, D=1.5).as_array(), SET1.as_array(), rtol=1e-12)


def test_normalized_to_paper_is_the_a_d_one_representative():
    q = NormalizedParams(rho=0.2, sigma=0.6, n=1.0, kappa_x=12.6, kappa_w=27.0)
    p = q.paper()
    assert (p.A, p.D) == (1.0, 1.0)
    # docs/science.md#the-equivalence-family: z0 = 1/rho, beta = sigma rho^n, gamma = (1 - sigma) rho^n, k = kx + kw rho
    assert p.z0 == pytest.approx(5.0)
    assert p.beta == pytest.approx(0.12) and p.gamma == pytest.approx(0.08)
    assert p.k == pytest.approx(18.0) and p.alpha == pytest.approx(0.7)


def test_three_equivalent_sets_give_the_same_output():
    q = SET1.normalized()
    exact = [q.paper(A=d["A"], D=d["D"]) for d in PRINTED]
    # the printed sets are these exact members rounded to the digits shown
    for member, printed in zip(exact, PRINTED, strict=True):
        np.testing.assert_allclose(member.as_array(), BoucWenParams(**printed).as_array(), rtol=2.5e-3)
    x = np.concatenate([np.linspace(0, 3, 1001), np.linspace(3, -2, 1001)[1:], np.linspace(-2, 1, 1001)[1:]])
    y1 = simulate(SET1, x).y_nm
    span = np.ptp(y1)
    for member in exact:
        assert np.max(np.abs(simulate(member, x).y_nm - y1)) / span < 1e-6


def test_normalized_form_needs_z0():
    p = BoucWenParams(alpha=0.5, k=1.0, D=1.0, A=1.0, beta=0.5, gamma=-1.5, n=2.0)  # seed Example 1
    assert p.z0 is None
    with pytest.raises(ParameterError, match=r"A/\(beta \+ gamma\) > 0"):
        p.normalized()


@pytest.mark.parametrize(("field", "value"), [("rho", 0.0), ("n", 0.9), ("kappa_x", -1.0), ("kappa_w", 0.0)])
def test_normalized_domain_is_checked(field, value):
    good = dict(rho=0.2, sigma=0.6, n=1.0, kappa_x=12.6, kappa_w=27.0)
    with pytest.raises(ParameterError) as err:
        NormalizedParams(**{**good, field: value})
    assert err.value.parameter == field


def test_table1_z0_matches_reference():
    # seed Table 1, docs/science.md#table-1-as-printed: z0 = 1/(beta + gamma) = 15.7
    t1 = BoucWenParams(alpha=0.3575, k=1.9567e5, D=1.7339e-6, A=1.0, beta=0.0364, gamma=0.0272, n=1.0)
    assert t1.z0 == pytest.approx(1 / 0.0636)
