"""gtcompile's version, in a module of its own so that the store and the export can
record it without importing the ``gtcompile`` package (which would close an import
cycle through the package's lazy ``build`` attribute)."""

__version__ = "0.4.0"
