"""FMU export of the usvx plant (METHOD.md eq. 1): see usvx.fmu.export."""
from .export import ExportError, export_fmu

__all__ = ["ExportError", "export_fmu"]
