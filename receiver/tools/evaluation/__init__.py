"""``occ-eval``: BER against exposure and SNR, exposure mismatch, every equalizer side by side,
and speed against error, written as a Markdown report with CSV files and PNG plots.

Every scene is simulated by :mod:`receiver.tools.simulate` and decoded by the receiver's own
:class:`~receiver.pipeline.FrameDecoder` (the code ``occ-rx --replay`` runs), frame by frame, in
memory; one scene is also written as a capture directory and decoded by a real
``occ-rx --replay`` process, and the report says whether both give the same packets.  Packets
are scored against the simulator's truth with the BER rule of docs/spec.md
(``receiver.tools.scoring``): data bits after de-stuffing, a missed packet counts half its bits,
zero errors are quoted with the bit count and the 95 % upper bound (rule of three), and every
point carries its exact Clopper-Pearson 95 % interval.

The package: ``grids`` (what is measured), ``run`` (scenes through methods, the replay check,
the speed part, the CLI), ``report`` (CSV files, Markdown tables, README.md) and ``plots`` (PNG
files from the CSV rows; needs the optional matplotlib).  Torch-free, like every receiver tool.

Methods (columns of every table; those without a shipped model are skipped and listed):

- ``none``: standardise and threshold;
- ``mlp``, ``cae2``, ``cae3``, ``cae1d``, ...: the ONNX models, chosen automatically by exposure
  (nearest training ESR) as the receiver does; with ``each_model`` the exposure grid also runs
  every cae2/cae3 model at every exposure (``cae2[444us]``, ...);
- ``mlse``: the Viterbi detector with timing, gain and offset estimated from the frame;
- ``mlse-cal``, ``cae-cal``: the same, with the exposure self-calibration (mismatch grid only);
- ``mlse-bound``: the same detector given the true channel (true exposure and chip period, the
  frame's true chip phase, gain/offset/noise fitted to the true chips): a reference line, not a
  receiver; same preprocessing and packet decoder as the others.

    occ-eval --grid reduced --out build/bench     (make bench: a few minutes on 2 cores)
    occ-eval --grid full --out docs/report         (make report)
    occ-eval --replot docs/report                  (the plots again, from the report's CSV files)
"""
