"""The public names of `aonet` resolve, and stay what they say after their modules are imported."""

import importlib


def test_public_names_resolve_to_the_documented_objects():
    import aonet

    for module in ("aonet.training", "aonet.reconstruct", "aonet.checkpoint", "aonet.models"):
        importlib.import_module(module)  # importing a submodule must not shadow a public function
    assert callable(aonet.train) and aonet.train is importlib.import_module("aonet.training").train
    assert aonet.Reconstructor is importlib.import_module("aonet.reconstruct").Reconstructor
    for name in aonet.__all__:
        assert getattr(aonet, name) is not None, name
