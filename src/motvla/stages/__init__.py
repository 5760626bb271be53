"""Training stages (LightningModules) joining the model and the data."""
