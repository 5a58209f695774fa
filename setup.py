"""Build hook: a wheel carries the viewer page and the three.js modules the page imports.

Editable installs (``make``) serve the checkout's ``viewer/`` directly; a built wheel has no
checkout beside it, so ``build_py`` copies the page and the few three.js files it loads
(from ``viewer/node_modules``, installed by ``make viewer``) into
``textmesh4d/viewer_dist``, where ``textmesh4d view`` looks first.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

VIEWER = Path(__file__).resolve().parent / "viewer"
PAGE_FILES = ("index.html", "main.js")
# what index.html's import map and main.js reach, and three's licence
THREE_FILES = (
    "LICENSE",
    "build/three.module.js",
    "build/three.core.js",
    "examples/jsm/controls/OrbitControls.js",
    "examples/jsm/loaders/GLTFLoader.js",
    "examples/jsm/utils/BufferGeometryUtils.js",
    "examples/jsm/utils/SkeletonUtils.js",
)


class BuildWithViewer(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return
        three = VIEWER / "node_modules" / "three"
        if not three.is_dir():
            self.warn(
                "viewer/node_modules is missing (run `make viewer`): no viewer page in the build"
            )
            return
        target = Path(self.build_lib) / "textmesh4d" / "viewer_dist"
        target.mkdir(parents=True, exist_ok=True)
        for name in PAGE_FILES:
            self.copy_file(str(VIEWER / name), str(target / name))
        for rel in THREE_FILES:
            dest = target / "node_modules" / "three" / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            self.copy_file(str(three / rel), str(dest))


setup(cmdclass={"build_py": BuildWithViewer})
