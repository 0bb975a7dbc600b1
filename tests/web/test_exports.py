import web


def test_every_exported_name_imports():
    for name in web.__all__:
        assert getattr(web, name) is not None, name
    assert sorted(web.__all__) == list(web.__all__)


def test_importing_web_starts_nothing():
    import threading

    before = {t.name for t in threading.enumerate()}
    import importlib

    importlib.reload(web)
    assert {t.name for t in threading.enumerate()} == before
