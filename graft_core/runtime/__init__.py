"""The online-adaptation runtime: chunked actor, interventions, episode recording, learner thread."""
