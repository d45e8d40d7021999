"""Ships the start-up hook ``pbrfit-llvm.pth`` into site-packages; the rest is in pyproject.toml.

A ``.pth`` file in site-packages runs its ``import`` lines at every interpreter start; this one
sets ``DRJIT_LIBLLVM_PATH`` (``pbrfit_llvm.py``) so that ``import mitsuba`` before
``import materials`` still gets a libLLVM that Dr.Jit 1.5 can use. Setuptools has no option
for a file at the root of site-packages, hence this ``build_py``:

- a regular wheel is made of ``build_lib``, whose root is site-packages: the hook goes there;
- an editable wheel (``pip install -e``) takes its files from the install command's
  ``install_lib`` (the unpacked wheel) and only links the sources: the hook goes there.
"""
import os

from setuptools import setup
from setuptools.command.build_py import build_py

HOOK = "pbrfit-llvm.pth"


class BuildPyWithStartupHook(build_py):
    """``build_py`` that also places ``pbrfit-llvm.pth`` at the root of what gets installed."""

    def run(self):
        super().run()
        self.copy_file(HOOK, os.path.join(self._hook_folder(), HOOK), preserve_mode=False)

    def _hook_folder(self) -> str:
        if getattr(self, "editable_mode", False):
            return self.get_finalized_command("install").install_lib
        return self.build_lib

    def get_outputs(self, include_bytecode=True):
        outputs = super().get_outputs(include_bytecode)
        return outputs if getattr(self, "editable_mode", False) else outputs + [os.path.join(self.build_lib, HOOK)]


setup(cmdclass={"build_py": BuildPyWithStartupHook})
