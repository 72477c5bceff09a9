"""Machine data (MJCF, bucket mesh, machine and material tables) and the bundled scenarios, as files.

Data only: code finds the files through these paths wherever the package is installed.
"""
from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent
MACHINE_YAML = MODELS_DIR / "machine.yaml"
MATERIALS_YAML = MODELS_DIR / "materials.yaml"
EXCAVATOR_XML = MODELS_DIR / "excavator.xml"
BUCKET_STL = MODELS_DIR / "meshes" / "bucket.stl"
# in a source tree the scenarios live in experiments/scenarios; an installed wheel carries them here
_installed = MODELS_DIR / "scenarios"
SCENARIOS_DIR = _installed if _installed.is_dir() else MODELS_DIR.parent / "experiments" / "scenarios"
