"""The stack: starting, supervising and stopping the services of `ems up` (processes, the
supervisor and its keeper, locks, systemd), their tokens and certificates, backups."""
