"""Part programs, measurement files, uncertainty, and the ISO 14253-1 decision."""
