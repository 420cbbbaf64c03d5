import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
# fake_server and the helpers import as top-level modules.
sys.path.insert(0, str(HERE))
# Child processes (the worker's environments, spawned) see the same paths.
os.environ["PYTHONPATH"] = os.pathsep.join(
    [str(HERE)] + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else [])
)
