"""Config files that are not config files: refused with one line naming the file, before
anything large or endless is read."""

import os
import threading

import pytest
import yaml

from lssm_cli.config.loader import MAX_CONFIG_BYTES, read_mapping
from lssm_cli.errors import ConfigError


@pytest.mark.parametrize("make, expected", [
    (lambda p: p.write_bytes(b"a: 1\n\xff\xfe\x00binary"), "not a text file"),
    (lambda p: p.write_bytes(os.urandom(4096) + b"\x80"), "not a text file"),
    (lambda p: p.write_text("a: '" + "x" * MAX_CONFIG_BYTES + "'\n"), "larger than a config file"),
    (lambda p: p.mkdir(), "not a regular file"),
    (lambda p: p.symlink_to("/dev/urandom"), "not a regular file"),
    (lambda p: p.symlink_to("/dev/zero"), "not a regular file"),
])
def test_files_that_cannot_be_configs(tmp_path, make, expected):
    path = tmp_path / "c.yaml"
    make(path)
    with pytest.raises(ConfigError, match=expected) as e:
        read_mapping(path)
    assert str(e.value).startswith(str(path)) and "\n" not in str(e.value)


def test_a_fifo_is_refused_without_blocking(tmp_path):
    path = tmp_path / "c.yaml"
    os.mkfifo(path)
    result = []
    t = threading.Thread(target=lambda: result.append(pytest.raises(ConfigError, read_mapping, path)), daemon=True)
    t.start()
    t.join(10)
    assert not t.is_alive(), "reading a FIFO as config blocked"
    assert "not a regular file" in str(result[0].value)


def test_a_config_just_under_the_cap_reads(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"a": "x" * (MAX_CONFIG_BYTES - 100)}))
    assert len(read_mapping(path)["a"]) == MAX_CONFIG_BYTES - 100
