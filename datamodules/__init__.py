"""LightningDataModules for gf tasks; configs select them by ``class_path``."""
