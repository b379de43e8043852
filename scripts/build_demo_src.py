"""Build ``~/.dreamctl/datasets/demo-src``: the demo dataset's sources with the source-human columns.

Same sources and options as ``demo`` (its ``.work/demo/dataset.json`` request) with today's
retargeting defaults; run with ``PYTHONPATH=. python scripts/build_demo_src.py [NAME]``.
"""

from __future__ import annotations

import sys

from protos.api_retarget import CreateDatasetRequest
from services.common.artifacts import ArtifactStore
from services.common.settings import CommonSettings
from services.retarget.builds import build_local

SOURCES = [
    {"format": "intermimic", "path": "demo/omomo/*.pt"},
    {"format": "mocap53", "path": "demo/climb/*/*.npy"},
    {"format": "g1", "path": "demo/g1/whole_body_tracking/*.npz"},
]


def main() -> None:
    """Build the dataset named by argv[1] (default demo-src) and print its directory."""
    name = sys.argv[1] if len(sys.argv) > 1 else "demo-src"
    settings = CommonSettings()
    request = CreateDatasetRequest.model_validate({"name": name, "sources": SOURCES})
    print(build_local(request, settings, ArtifactStore(settings.home)))


if __name__ == "__main__":
    main()
