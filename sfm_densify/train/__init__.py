"""Training of LDCM-small, the project's own point-map refiner (needs the ``[train]`` extra).

Nothing in the core imports this package. Entry points (``python -m sfm_densify.train``):

``data OUT``
    Generates the training frames once, offline and deterministically, from the demo
    scene generator (seeds of 1000 and up; evaluation scenes use 0-99), with sparse
    inputs of every kind the product sees and the pipeline's own coarse depth
    (:mod:`.data`).
``fit DATA RUN``
    Trains (resumable; seeds fixed; config, loss CSV and plot written next to the
    weights) (:mod:`.trainer`).
``export RUN OUT.onnx``
    Writes the ONNX file with the refiner contract and its provenance (:mod:`.export`).

Modules: :mod:`.network` (the network), :mod:`.losses` (the paper's three losses),
:mod:`.data`, :mod:`.trainer`, :mod:`.export`.
"""
