import importlib
import pkgutil

import pyengine
import pyengine.errors as errors


def _import_all_modules():
    for m in pkgutil.iter_modules(pyengine.__path__):
        if not m.name.startswith("_"):
            importlib.import_module(f"pyengine.{m.name}")


def _subclasses(cls):
    for sub in cls.__subclasses__():
        yield sub
        yield from _subclasses(sub)


def test_every_error_class_that_sets_an_exit_code_has_its_own():
    _import_all_modules()  # error classes defined anywhere in the package
    seen = {}
    for cls in _subclasses(errors.PyengineError):
        if "exit_code" in vars(cls):
            code = cls.exit_code
            assert 0 < code < 126, cls
            assert code not in seen, f"{cls.__name__} and {seen.get(code)} share exit code {code}"
            seen[code] = cls.__name__
    assert errors.PyengineError.exit_code not in seen


def test_message_names_the_file():
    e = errors.ModelFileError("checksum mismatch", "/x/m.npz")
    assert str(e) == "/x/m.npz: checksum mismatch" and e.path == "/x/m.npz"
    assert "line 3" in str(errors.LandmarkFileError("bad", "a.pts", line=3))
