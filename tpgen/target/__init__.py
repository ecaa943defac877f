"""Target stage: the controller on a processor, the last stage of the pipeline.

What runs on the board and what it costs there:

* :mod:`~tpgen.target.boards`: the boards, as data (``firmware/boards/<board>/``);
* :mod:`~tpgen.target.firmware`: build the Cortex-M4 image around a generated module;
* :mod:`~tpgen.target.flash`: check a build and program it into a board;
* :mod:`~tpgen.target.target_cost`: the instructions, cycles and stack of one step,
  counted in an emulator; :mod:`~tpgen.target.cycles`: the Cortex-M4 cycle table that
  bounds them.

How the host talks to the firmware (processor- and hardware-in-the-loop), bottom up:

* :mod:`~tpgen.target.links`: the transports that move bytes (qemu, a serial port);
* :mod:`~tpgen.target.codec`: the frame format, pure functions over bytes;
* :mod:`~tpgen.target.channel`: frames over a link, the link's state and figures;
* :mod:`~tpgen.target.protocol`: the protocol's state machine (handshake, windowed
  stepping, fault injection);
* :mod:`~tpgen.target.session`: a session with the firmware (open, step, stop, check);
* :mod:`~tpgen.target.pil_loop`: the PIL and HIL closed loops and the step's cost.
"""
