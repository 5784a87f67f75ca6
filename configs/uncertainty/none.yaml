# nothing drawn: every sample is the nominal params.* (useful to time the engine)
fields: {}
