import server
import server.services


def test_every_exported_name_imports():
    for module in (server, server.services):
        for name in module.__all__:
            assert getattr(module, name) is not None, f"{module.__name__}.{name}"


def test_create_app_is_exported():
    assert callable(server.create_app)
