"""Value iteration networks: the models, their reward-map inputs, training and route read-out."""
