"""The Viser operator UI."""

__all__: list[str] = []
