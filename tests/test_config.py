"""Presets: importable modules of the configs package, and loadable from a file path."""

import shutil
from pathlib import Path

import pytest

from jaxnormals import config as config_lib
from jaxnormals.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_presets_import_as_modules_and_load_from_a_path():
    from configs import cpu, quick

    assert quick.get_config() == config_lib.load_preset(ROOT / "configs" / "quick.py")
    # quick builds on cpu's network by importing it, not by loading its file.
    assert quick.get_config().model == cpu.get_config().model
    assert quick.get_config().name == "quick" and cpu.get_config().name == "cpu"
    paper = config_lib.load_preset(ROOT / "configs" / "paper.py", scales=(0.01, 0.03))
    assert paper.model.scales == (0.01, 0.03) and paper.train.batch_size == 16


def test_a_preset_outside_a_package_and_a_shadowed_package(tmp_path):
    lone = tmp_path / "mine.py"
    lone.write_text("from jaxnormals.config import Config\n\n"
                    "def get_config():\n    return Config(name='mine')\n")
    assert config_lib.load_preset(lone).name == "mine"
    import configs  # the repository's package is imported first ...

    assert Path(configs.__file__).parent == ROOT / "configs"
    copy = Path(shutil.copytree(ROOT / "configs", tmp_path / "configs"))
    # ... so a copy elsewhere is refused rather than confused with it.
    with pytest.raises(ConfigError, match="another 'configs' package was imported first"):
        config_lib.load_preset(copy / "quick.py")
    with pytest.raises(ConfigError, match="does not exist"):
        config_lib.load_preset(tmp_path / "absent.py")
