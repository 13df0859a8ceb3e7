"""The package's version (the package root re-exports it as ``cavmerge.__version__``): a
module of the base layer, so that `cavmerge.io` and the CLI read it without importing the
package root (whose ``__getattr__`` loads `cavmerge.api`, which imports `cavmerge.io`)."""

__version__ = "0.1.0"  # = pyproject.toml's version
