from pathlib import Path

from pydantic import BaseModel

from server.settings import ControllerSettings, LoopSettings, Settings, ZenohSettings

DOC = Path(__file__).resolve().parents[2] / "docs" / "settings.md"


def test_every_setting_is_documented():
    text = DOC.read_text()
    models = (
        ("", Settings),
        ("control.", LoopSettings),
        ("zenoh.", ZenohSettings),
        ("controller.", ControllerSettings),
    )
    for prefix, model in models:
        for name, field in model.model_fields.items():
            nested = isinstance(field.annotation, type) and issubclass(field.annotation, BaseModel)
            if nested:  # documented field by field
                continue
            assert f"`{prefix}{name}`" in text, f"docs/settings.md lacks `{prefix}{name}`"
