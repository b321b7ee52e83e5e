"""The exam: events, the FSM, the state fold, the protocol config, the exam loop."""
