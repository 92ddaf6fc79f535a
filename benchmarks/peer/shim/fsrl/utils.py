"""``DummyLogger`` as OSRL's trainers use it: ``store`` takes the step's statistics and keeps
nothing. ``WandbLogger`` is imported for type hints only."""


class DummyLogger:
    def store(self, **kwargs) -> None:
        pass


WandbLogger = DummyLogger
