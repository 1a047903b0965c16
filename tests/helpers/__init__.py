"""Test helpers shared by the suite (fixture generators, fake plugins)."""
