"""Small generated episodes with posed anny actors for the editing tests (skipped, saying so, without anny or
embreex)."""

from __future__ import annotations

import pytest


def actor_episode(tmp_path_factory: pytest.TempPathFactory, name: str, values: dict):
    """(the generated episode, its body model) of the generator's settings `values`."""
    pytest.importorskip("anny")
    pytest.importorskip("embreex")
    from services.humans.body.anny import AnnyBody
    from shared.synthetic.sitcom import generate_sitcom_episode, sitcom_config

    body = AnnyBody()
    return generate_sitcom_episode(tmp_path_factory.mktemp(name), sitcom_config(values), body), body
