"""The live service's state: fleet fixes streamed in, maps kept by the batch ingest's rules."""
