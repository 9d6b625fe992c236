"""pytest plugin for test/ros/test_required_packages.py: makes installed packages look absent.

``PLCBF_HIDE_PACKAGES=rclpy,rosbags python -m pytest -p hide_packages_plugin ...`` (with this folder on
PYTHONPATH): from the moment pytest loads the plugin, before any conftest, importing one of those
packages (or a submodule) raises ModuleNotFoundError, as on a machine where it is not installed.
"""
import os
import sys

HIDDEN = {n.strip() for n in os.environ.get("PLCBF_HIDE_PACKAGES", "").split(",") if n.strip()}


class _Hide:
    def find_spec(self, fullname, path=None, target=None):
        if fullname.split(".")[0] in HIDDEN:
            raise ModuleNotFoundError(f"No module named {fullname!r} (hidden by hide_packages_plugin)", name=fullname)
        return None


for _name in [m for m in sys.modules if m.split(".")[0] in HIDDEN]:
    del sys.modules[_name]
sys.meta_path.insert(0, _Hide())
