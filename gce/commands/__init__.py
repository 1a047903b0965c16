"""CLI verbs owned by the core package (each: ``add_arguments(parser)`` and ``run(args)``)."""
