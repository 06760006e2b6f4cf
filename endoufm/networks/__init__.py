"""The networks of EndoUFM; ``build.build_networks(opts)`` assembles them from options."""
