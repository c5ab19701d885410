"""The course models of notebooks 04 and 05: shared configs and run directories (training is covered by nbval)."""

import pytest

from hmdlib.errors import ConfigError
from hmdlib.training import CHECKPOINT_NAME, course_configs


def test_course_configs_cover_the_five_settings_and_share_model0s_decoder(tmp_path):
    configs, run_dirs = course_configs(scale=2, cache_dir=tmp_path)
    assert sorted(configs) == [0, 1, 2, 3, 4]
    assert [c.setting for c in configs.values()] == [0, 1, 2, 3, 4]
    assert len(set(run_dirs.values())) == 5
    assert all(d.parent == tmp_path / "course" and d.name.endswith("_x2") for d in run_dirs.values())
    for s in (3, 4):
        assert configs[s].decoder_checkpoint == str(run_dirs[0] / CHECKPOINT_NAME)
    base, _ = course_configs(scale=1, cache_dir=tmp_path)
    assert configs[1].max_epochs == 2 * base[1].max_epochs
    assert configs[1].data_minutes == pytest.approx(2 * base[1].data_minutes)


@pytest.mark.parametrize("scale", [0, -1, 1.5, "2"])
def test_course_scale_must_be_a_positive_integer(scale, tmp_path):
    with pytest.raises(ConfigError, match="scale"):
        course_configs(scale=scale, cache_dir=tmp_path)


def test_missing_course_config_dir_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="course configs not found"):
        course_configs(config_dir=tmp_path / "nope", cache_dir=tmp_path)
