import numpy as np
import pytest

from drake_recon.objects.categories import generate
from drake_recon.objects.export import write_object
from drake_recon.world import Scenario, build_world
from perception.scanning import Scanner


@pytest.fixture(scope="session")
def object_dirs(tmp_path_factory):
    """Write objects on demand, once per session: object_dirs(category, seed, variant)."""
    root = tmp_path_factory.mktemp("objects")
    made = {}

    def make(category, seed, variant="default"):
        key = (category, seed, variant)
        if key not in made:
            out = root / f"{category}_{seed}_{variant}"
            write_object(generate(category, seed, variant), out)
            made[key] = out
        return made[key]

    return make


@pytest.fixture(scope="session")
def scanner_of(object_dirs):
    """One Scanner per object, so the visibility dome is built once."""
    made = {}

    def make(category, seed, variant="default", noise=True):
        key = (category, seed, variant, noise)
        if key not in made:
            scenario = Scenario(object_dir=str(object_dirs(category, seed, variant)))
            scenario.scan.noise.enabled = noise
            made[key] = Scanner(build_world(scenario))
        return made[key]

    return make


def scan_with(scanner, fractions, seed=0):
    world = scanner.world
    context = world.diagram.CreateDefaultContext()
    world.set_open_fractions(context, fractions)
    return scanner.scan(context, np.random.default_rng(seed)), context
