"""Tokyo Drift learning: training data (recipe, shards), the network, training, model directories."""
