"""The stage graph, the content-addressed artifact store and one runner per stage."""
