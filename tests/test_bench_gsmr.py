"""The speed benchmark's own logic, without a device run: the variant plan, the FLOP count
of convolutions and dots from HLO (hand-computed), the lever names of profiles, the
comparisons and table of a result, the parameters cast once for inference."""
import jax
import jax.numpy as jnp
import pytest

from eval import bench_gsmr, bench_report, profile_summary
from jaxtog.configs import ConfigError


def test_plan_orders_configs_variants_and_components():
    defined = bench_gsmr.parse_defines(["rpn96=model.rpn_channels=96;model.fc_dim=512"])
    assert defined == {"rpn96": ("model.rpn_channels=96", "model.fc_dim=512")}
    plan = bench_gsmr.parse_plan("base,all,@components,quick:all,rpn96", "paper", defined)
    assert [(c, v) for c, v, _ in plan] == [("paper", "base"), ("paper", "all"), ("@", "components"),
                                           ("quick", "all"), ("paper", "rpn96")]
    assert set(plan[1][2]) == {"model.norm_impl=fused", "model.roi_align_impl=gather_f32",
                               "model.nms_impl=packed", "model.proposal_topk=per_level"}
    assert bench_gsmr.parse_plan("@components", "paper", {})[0][:2] == ("paper", "base")
    with pytest.raises(ConfigError, match="unknown variant 'fast'"):
        bench_gsmr.parse_plan("base,fast", "paper", {})
    with pytest.raises(ConfigError, match="--define"):
        bench_gsmr.parse_defines(["no_items"])


@pytest.mark.parametrize("argv, message", [
    (["--variants", "base,fast"], "error: --variants 'fast': unknown variant 'fast'"),
    (["--define", "no_items"], "error: --define 'no_items': expected NAME="),
    (["--config", "tiny", "--set", "model.nonexistent=1"], "error: config: unknown model settings ['nonexistent']"),
    (["--config", "no_such_config"], "error: "),
])
def test_bad_command_lines_are_one_line_and_exit_2(argv, message, capsys):
    assert bench_gsmr.main(argv + ["--count-only"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith(message), err


def test_every_variant_is_a_valid_model_config():
    from train import gsmr
    for name, overrides in bench_gsmr.VARIANTS.items():
        config = gsmr.load_config("paper")
        for item in overrides:
            gsmr.apply_override(config, item)
        gsmr.model_config(config)          # raises on an unknown or ill-typed field


def test_matmul_costs_count_convolutions_and_dots_by_lever_and_pass():
    b, h, w, cin, cout, k = 2, 8, 8, 3, 4, 5

    def f(x, wt, m):
        with jax.named_scope("roi_align"):
            y = jax.lax.conv_general_dilated(x, wt, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return jnp.sum(y @ m)

    args = (jnp.zeros((b, h, w, cin), jnp.bfloat16), jnp.zeros((3, 3, cin, cout), jnp.bfloat16),
            jnp.zeros((cout, k), jnp.bfloat16))
    lowered = jax.jit(jax.grad(f, argnums=(0, 1, 2))).lower(*args)
    got = profile_summary.matmul_costs(lowered.as_text(dialect="hlo", debug_info=True))
    # 3x3 'SAME' on 8 x 8: (3 * 8 - 2)^2 (output, tap) pairs meet an input pixel, not padding.
    conv = 2 * b * cout * cin * (3 * h - 2) * (3 * w - 2)
    dot = 2 * b * h * w * cout * k
    # Forward: one conv, one dot. Backward: conv data + weight gradients, dot's two.
    assert got["by_scope"]["roi_align (fwd)"]["flops"] == conv
    assert got["by_scope"]["roi_align (bwd)"]["flops"] == 2 * conv
    assert got["flops"] == 3 * conv + 2 * dot
    # XLA's own count of the forward conv alone agrees.
    fwd = jax.jit(lambda x, wt: jax.lax.conv_general_dilated(x, wt, (1, 1), "SAME",
                                                             dimension_numbers=("NHWC", "HWIO", "NHWC")))
    assert fwd.lower(*args[:2]).cost_analysis()["flops"] == conv
    fwd_bytes = 2 * (b * h * w * cin + 9 * cin * cout + b * h * w * cout)
    assert got["by_scope"]["roi_align (fwd)"]["bytes"] == fwd_bytes


def test_profile_scopes_name_the_levers():
    assert profile_summary.scope("jit(step)/transpose(jvp(GSMRCNN))/backbone/layer1_block0/bn1/group_norm/gn/mul") \
        == "group_norm"
    assert profile_summary.scope("jit(step)/jvp(GSMRCNN)/proposals/vmap(nms)/while/body/reduce_or") == "nms"
    assert profile_summary.scope("jit(step)/jvp(GSMRCNN)/fpn/output2/conv_general_dilated") == "fpn"


def _run(variant, ips, losses, **kw):
    return {"config": "paper", "variant": variant, "overrides": [], "images_per_s": ips, "loss_trace": losses,
            "flops_per_image": 5e11, "step": {"median_ms": 3200 / ips, "p10_ms": 3100 / ips, "p90_ms": 3300 / ips},
            "compile_s": 100.0, "warmup_s": [2.0], "params_m": 72.3, **kw}


def test_comparisons_and_table_of_a_result():
    result = {"device": "1 x NVIDIA H100 80GB HBM3", "batch_size": 32, "image_size": [480, 640],
              "ceilings": {"matmul_bf16_tflops": 750.0, "copy_gb_s": 2900.0, "datasheet_bf16_tflops": 989.4,
                           "datasheet_gb_s": 3350.0},
              "torchvision": {"eager": {"images_per_s": 25.0, "step": {"median_ms": 1280, "p10_ms": 1270, "p90_ms": 1300},
                                        "warmup_s": [9.0], "loss": 2.2},
                              "compile": {"setting": "compile", "skipped": "not run: 60 s left"}},
              "variants": [_run("base", 300.0, [4.0, 3.5, 3.0, 2.9, 2.8, 2.0, 1.0], init_s=31.0),
                           _run("all", 450.0, [4.0, 3.5, 3.03, 2.9, 2.8, 1.5, 1.5]),
                           {"config": "quick", "variant": "all", "skipped": "skipped quick:all: needs ~120 s, 40 s left"}],
              "detect_b1": [{"config": "paper", "variant": "base", "params": "float32", "compile_s": 20.0,
                             "latency": {"median_ms": 8.2, "p10_ms": 8.1, "p90_ms": 8.4}}],
              "skipped": ["skipped quick:all: needs ~120 s, 40 s left"]}
    bench_report.add_comparisons(result)
    base, fast = result["variants"][:2]
    assert base["vs_base"] == 1.0 and fast["vs_base"] == pytest.approx(1.5)
    assert fast["loss_max_rel_diff_vs_base"] == pytest.approx(0.01)            # first 5 steps
    assert fast["loss_max_rel_diff_vs_base_all_steps"] == pytest.approx(0.5)   # the drift after
    assert fast["vs_torchvision"] == {"eager": pytest.approx(18.0)}
    assert fast["tflops_per_s"] == pytest.approx(225.0)          # 5e11 x 450 / 1e12
    assert fast["fraction_of_measured_peak"] == pytest.approx(0.3)
    text = bench_report.format_table(result)
    assert "paper:all" in text and "450.0" in text and "30/23%" in text
    assert "not run: 60 s left" in text and "skipped quick:all" in text and "8.20" in text


def test_budget_skips_what_would_not_finish():
    import time
    b = bench_gsmr.Budget(time.time() + 50)
    assert b.skip(10, "x") is None
    assert "needs ~100 s" in b.skip(100, "paper:all")
    assert bench_gsmr.Budget(None).skip(1e9, "y") is None


def test_host_pipeline_is_timed_from_the_pngs_and_from_the_decoded_cache(tmp_path):
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from test_data_pipeline import write_toy_ocid
    from train import gsmr
    config = gsmr.load_config("tiny")
    config["dataset"]["root"] = str(write_toy_ocid(tmp_path / "ds", scenes=3))
    from eval.bench_pipeline import bench_pipeline
    got = bench_pipeline(config, config["dataset"]["root"], batches=2)
    assert got["png_reader"]["images_per_s"] > 0 and got["decoded_cache"]["images_per_s"] > 0
    assert got["decoded_cache"]["build_s"] > 0
    assert got["images_per_s"] == got["png_reader"]["images_per_s"]      # tiny: decode_cache off
    assert not list(tmp_path.glob("**/decoded-p*"))                         # scratch removed


def test_host_pipeline_command_line(tmp_path, capsys):
    import json as _json
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).parent))
    from test_data_pipeline import write_toy_ocid
    from eval import bench_pipeline
    root = write_toy_ocid(tmp_path / "ds", scenes=3)
    assert bench_pipeline.main(["--data", str(root), "--config", "tiny", "--batches", "1",
                                "--set", "train.decode_cache=True"]) == 0
    got = _json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert got["images_per_s"] == got["decoded_cache"]["images_per_s"] > 0
    assert bench_pipeline.main(["--data", str(tmp_path / "nowhere"), "--config", "tiny"]) == 2
    assert "nowhere" in capsys.readouterr().err
