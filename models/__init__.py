"""What a model is: the Artifact record, the model registry, checkpoint IO, the records of its measurement."""
