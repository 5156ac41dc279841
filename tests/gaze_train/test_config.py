"""`FitConfig` / `PolicyConfig` as a specification: what they refuse (one `ConfigError` line), what
survives their JSON, and how `gaze-train fit` merges `--config FILE` with the flags given.

The per-field number ranges are specified in tests/gaze_train/test_reliability.py
(`test_out_of_range_numbers_are_refused_by_the_config`); these tests cover the rest.
"""

from __future__ import annotations

import json

import pytest

from gaze_train.choices import AttentionForm, KLHeads
from gaze_train.config import FitConfig, PolicyConfig
from gaze_train.errors import ConfigError
from tests.support.train import one_line, train_cli


def refusal(cfg: FitConfig | PolicyConfig) -> str:
    """The message `cfg.check()` refuses with, checked to be one line."""
    with pytest.raises(ConfigError) as refused:
        cfg.check()
    message = str(refused.value)
    assert "\n" not in message
    return message


# --- refusals ----------------------------------------------------------------------------------------


def test_a_model_width_that_the_heads_do_not_divide_is_refused():
    assert refusal(PolicyConfig(dim=30, heads=4)) == "policy.dim=30 must be divisible by policy.heads=4"


def test_more_executed_steps_than_the_chunk_holds_are_refused():
    assert refusal(PolicyConfig(chunk=4, n_action_steps=5)) == "policy.n_action_steps must be in 1..chunk (4)"


def test_a_bool_is_not_accepted_as_a_count():
    # JSON `true` is an int to Python; a step count of True is a typo, not 1 step
    assert refusal(FitConfig(steps=True)) == "--steps True: must be an integer >= 1"


def test_an_unknown_choice_in_the_config_names_the_field_and_the_choices():
    with pytest.raises(ConfigError, match=r"^kl_heads='all': expected one of mean, each$"):
        FitConfig.from_dict({"kl_heads": "all"})


def test_a_choice_set_after_construction_is_checked_too():
    cfg = FitConfig()
    cfg.policy.attention = "cross"  # type: ignore[assignment]
    assert refusal(cfg) == "policy.attention='cross': expected one of readout, self"


def test_an_unknown_policy_field_is_refused_naming_the_file_and_the_field(tmp_path):
    path = tmp_path / "fit.json"
    path.write_text(json.dumps({"policy": {"depht": 2, "dim": 64}}))
    with pytest.raises(ConfigError) as refused:
        FitConfig.load(path)
    assert str(refused.value) == f"{path}: policy: unknown field(s) depht"


def test_a_policy_that_is_not_a_json_object_is_refused():
    with pytest.raises(ConfigError, match=r"^config: policy: expected a JSON object of fields, got list$"):
        FitConfig.from_dict({"policy": [64, 4]})


def test_a_missing_config_file_is_one_line(tmp_path):
    with pytest.raises(ConfigError) as refused:
        FitConfig.load(tmp_path / "absent.json")
    assert str(refused.value) == f"{tmp_path / 'absent.json'}: no such config file"


def test_a_config_file_that_is_not_json_is_one_line(tmp_path):
    path = tmp_path / "fit.json"
    path.write_text('{"steps": 10,\n "lr": }\n')
    with pytest.raises(ConfigError) as refused:
        FitConfig.load(path)
    assert str(refused.value).startswith(f"{path}: invalid JSON (") and "\n" not in str(refused.value)


# --- JSON ---------------------------------------------------------------------------------------------


def _changed() -> FitConfig:
    """A config with a non-default value in every kind of field (number, enum, list, dict, nested)."""
    return FitConfig(
        dataset="/data/pick",
        gaze="/data/pick-gaze",
        lambda_=0.3,
        kl_heads=KLHeads.each,
        steps=7,
        train_episodes_list=[0, 2],
        val_episodes_list=[1],
        policy=PolicyConfig(
            attention=AttentionForm.self_, cameras=["top", "wrist"], lerobot={"num_vlm_layers": 2}
        ),
    )


def test_the_config_survives_its_json_unchanged():
    cfg = _changed()
    again = FitConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    assert again.kl_heads is KLHeads.each and again.policy.attention is AttentionForm.self_


def test_lambda_is_saved_under_the_name_users_write():
    saved = _changed().to_dict()
    assert saved["lambda"] == 0.3 and "lambda_" not in saved


def test_gaze_is_saved_as_the_string_gaze_takes():
    assert _changed().to_dict()["gaze"] == "/data/pick-gaze"
    assert FitConfig(gaze="uniform").to_dict()["gaze"] == "uniform"


def test_a_saved_config_loads_back_equal_and_leaves_no_staging_file(tmp_path):
    cfg = _changed()
    cfg.save(tmp_path / "config.json")
    assert FitConfig.load(tmp_path / "config.json") == cfg
    assert [p.name for p in tmp_path.iterdir()] == ["config.json"]


def test_a_config_file_may_set_any_subset_of_the_fields(tmp_path):
    path = tmp_path / "fit.json"
    path.write_text(json.dumps({"lambda": 0.5, "policy": {"dim": 64}}))
    cfg = FitConfig.load(path)
    assert (cfg.lambda_, cfg.policy.dim) == (0.5, 64)
    assert (cfg.steps, cfg.policy.depth) == (FitConfig().steps, PolicyConfig().depth)


def test_lambda_warms_up_linearly_and_is_zero_without_gaze():
    cfg = FitConfig(gaze="uniform", lambda_=0.4, lambda_warmup=4)
    assert [cfg.lambda_at(s) for s in range(5)] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.4])
    assert FitConfig(gaze="none", lambda_=0.4).lambda_at(10) == 0.0


def test_the_lr_warms_up_then_decays_to_a_tenth_of_its_peak():
    from gaze_train.trainer import lr_factor

    assert [lr_factor(s, 4, 1000) for s in range(4)] == pytest.approx([0.25, 0.5, 0.75, 1.0])
    assert lr_factor(4, 4, 1000) == pytest.approx(1.0) and lr_factor(1000, 4, 1000) == pytest.approx(0.1)


def test_a_short_run_warms_up_for_at_most_a_tenth_of_its_steps():
    from gaze_train.trainer import lr_factor

    assert lr_factor(5, 100, 60) == pytest.approx(1.0, abs=1e-3)  # 6 warm-up steps, not 100
    assert lr_factor(2, 100, 60) == pytest.approx(0.5)
    assert lr_factor(0, 100, 5) > 0.9  # under 10 steps: no warm-up at all


# --- --config FILE and flags (`gaze-train fit`; refused by the config check, before any data is read) ----


def _fit_refusal(tmp_path, file: dict, *flags) -> str:
    config = tmp_path / "fit.json"
    config.write_text(json.dumps(file))
    out = tmp_path / "run"
    line = one_line(
        train_cli("fit", tmp_path / "no-dataset", "--config", config, "--output", out, *flags, expect=2)
    )
    assert not out.exists()
    return line


def test_a_config_file_value_stays_when_its_flag_is_not_given(tmp_path):
    # the flag's default (3e-4) would pass: the refusal shows the file's 0 was used
    assert _fit_refusal(tmp_path, {"lr": 0}) == "error: --lr 0: must be a finite number > 0 and <= 1"


def test_a_flag_given_overrides_the_config_file(tmp_path):
    # batch_size is checked before lr: the refusal moves on to lr once --batch-size replaces the file's 0
    line = _fit_refusal(tmp_path, {"batch_size": 0, "lr": 0}, "--batch-size", 4)
    assert line == "error: --lr 0: must be a finite number > 0 and <= 1"


def test_a_policy_flag_overrides_the_nested_policy_of_the_config_file(tmp_path):
    file = {"policy": {"grid": 0, "dim": 30}}
    assert _fit_refusal(tmp_path, file) == "error: --grid 0: must be an integer >= 1"
    line = _fit_refusal(tmp_path, file, "--grid", 4)
    assert line == "error: policy.dim=30 must be divisible by policy.heads=4"
