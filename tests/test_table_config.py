"""TableConfig's checks and the method configs of ``--config METHOD.FIELD=VALUE``."""

import pytest

from train.table_config import TableConfig, parse_config_overrides


def test_bad_table_config_raises(tmp_path):
    data, out = str(tmp_path / "data"), str(tmp_path / "out")
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        TableConfig(data=data, out=out, methods=("nope",))
    with pytest.raises(ValueError, match="unknown level"):
        TableConfig(data=data, out=out, levels=("level9",))
    with pytest.raises(ValueError, match="seeds"):
        TableConfig(data=data, out=out, seeds=0)


def test_config_overrides_parse_and_refuse_bad_items():
    from duskill_mjx.methods.fist import FISTConfig

    got = dict(parse_config_overrides(
        ["fist*.negatives=batch", "FIST*.bank_stride=5", "fist*.temperature=0.5",
         "duskill.delta=0.25"], ("fist*", "duskill")))
    assert got["fist*"]["config"] == FISTConfig(negatives="batch", bank_stride=5,
                                                temperature=0.5)
    assert got["duskill"]["config"].delta == 0.25
    assert dict(parse_config_overrides(["fist*.bank_stride=none"], ("fist*",)))[
        "fist*"]["config"].bank_stride is None
    for item, match in [("fist*.negatives", "METHOD.FIELD=VALUE"),
                        ("negatives=batch", "METHOD.FIELD=VALUE"),
                        ("bc.lr=0.1", "not among --methods"),
                        ("fist*.nope=1", "no field 'nope'"),
                        ("fist*.bank_size=big", "bank_size takes int"),
                        ("fist*.negatives=others", "negatives"),
                        ("fist*.bank_size=0", "bank_size")]:
        with pytest.raises(ValueError, match=match):
            parse_config_overrides([item], ("fist*",))
    with pytest.raises(ValueError, match="given twice"):
        parse_config_overrides(["fist*.lr=0.1", "fist*.lr=0.2"], ("fist*",))
