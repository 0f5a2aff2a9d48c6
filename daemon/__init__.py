"""The long-running controller: state machine, reference store, Rerun recorder, control
socket, scheduler and the ``acr`` command line."""
