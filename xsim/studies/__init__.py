"""Cross-validation studies over the backends: ``validate`` (roll to rest, gaps to the cone,
the reference and each other), ``bench`` (speed against accuracy), ``stability`` (hard cases),
``select`` (which backend to trust), ``report`` (HTML from their JSON), ``reference`` (the
user's measurements of the real hand)."""
