"""experiments.probes.step_kernels: the compiled step's instructions by kind."""

import pytest

from experiments.probes import step_kernels

HLO = """HloModule jit_f, entry_computation_layout={(f32[4]{0})->f32[4]{0}}

%fused_computation (param_0: f32[4]) -> f32[4] {
  %param_0 = f32[4]{0} parameter(0)
  ROOT %negate.1 = f32[4]{0} negate(f32[4]{0} %param_0)
}

ENTRY %main.5 (Arg_0.1: f32[4]) -> f32[4] {
  %Arg_0.1 = f32[4]{0} parameter(0)
  %negate_fusion = f32[4]{0} fusion(f32[4]{0} %Arg_0.1), kind=kLoop, calls=%fused_computation
  %dot.2 = f32[] dot(f32[4]{0} %negate_fusion, f32[4]{0} %Arg_0.1), lhs_contracting_dims={0}, rhs_contracting_dims={0}
  ROOT %add_fusion = f32[4]{0} fusion(f32[4]{0} %negate_fusion), kind=kLoop, calls=%fused_computation
}
"""


def test_instruction_kinds_counts_the_entry_computation_only():
    kinds = step_kernels.instruction_kinds(HLO)
    # the fused computation's own parameter and negate are not the entry's
    assert kinds == {"parameter": 1, "fusion": 2, "dot": 1}


def test_instruction_kinds_rejects_text_without_an_entry():
    with pytest.raises(ValueError, match="ENTRY"):
        step_kernels.instruction_kinds("HloModule m\n")


@pytest.mark.parametrize("argv, message", [
    (["--method", "ppo", "--preset", "smoke"], "paper"),
    (["--method", "hnppo", "--preset", "smoke", "--update-rule", "output"], "paper"),
    (["--method", "hnppo", "--preset", "smoke", "--update-rule", "paper", "--task", "6"], r"\[0, 5\]"),
    (["--method", "hnppo", "--preset", "smoke", "--update-rule", "paper", "--task", "x"], "invalid int"),
    (["--method", "hnppo", "--preset", "smoke", "--update-rule", "paper", "--task"], "expected one argument"),
])
def test_bad_input_is_refused_before_anything_compiles(argv, message, capsys):
    import re

    with pytest.raises(SystemExit) as exc:
        step_kernels.main(argv)
    assert exc.value.code == 2  # argparse's usage error, not a traceback
    err = capsys.readouterr().err
    assert "step_kernels" in err and re.search(message, err), err


@pytest.mark.slow
def test_the_paper_step_runs_more_kernels_than_its_variants_and_ppo(capsys):
    import json

    res = step_kernels.main(["--method", "hnppo", "--preset", "smoke", "--update-rule", "paper"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["kinds"] == res and out["task"] == 5
    fusions = {name: kinds["fusion"] for name, kinds in res.items()}
    # the lookahead adds the optimizer's candidate step; the regularizer its forward and backward, whose
    # matmuls over the held slots PPO's step has no counterpart of
    assert fusions["paper"] >= fusions["no_lookahead"] > fusions["no_regularizer"] > 0
    assert res["paper"]["dot"] > res["no_regularizer"]["dot"] > res["ppo"]["dot"] > 0
