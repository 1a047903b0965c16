"""A plugin module that fails at import, as a broken third-party plugin would."""

raise ImportError("libfancy.so: cannot open shared object file")
