"""mechanical.link: the serial hardware link (the cameras' DSP centroids, the sensor card's 12-bit channels,
commands with acknowledgements, heartbeats) and its emulator. The protocol, byte by byte: ``PROTOCOL.md`` here.

The host's side is :class:`LinkReader` (a thread reads any pyserial URL; the run loop polls it without blocking);
the device's is :class:`Emulator` (the virtual rig or a recording played as the hardware would, with faults on
demand; :func:`slitlamp_card_source` plays the slit lamp's sensor card). Names are imported from their modules on
first use, so ``import mechanical.link`` loads neither pyserial nor the twin.
"""

from __future__ import annotations

from mechanical.lazy import lazy_exports

_EXPORTS = {
    **{n: "mechanical.link.framing" for n in ("VERSION", "Deframer", "DeframerStats", "FrameError", "RawFrame",
                                               "decode_frame", "encode_frame")},
    **{n: "mechanical.link.protocol" for n in ("Ack", "CentroidPacket", "Command", "Heartbeat", "Hello", "MsgType",
                                                "Opcode", "SensorPacket", "Status", "decode", "encode")},
    **{n: "mechanical.link.sequence" for n in ("SequenceCounts", "SequenceTracker")},
    **{n: "mechanical.link.sensors" for n in ("SLOWEST_TICK_S", "LinkDescription", "LinkDescriptionError",
                                               "LinkSettings", "SensorChannel", "SensorValue", "SwitchTimeline",
                                               "default_link_path", "load_link_description",
                                               "parse_link_description", "switch_pending_cap")},
    **{n: "mechanical.link.assembler" for n in ("ExposureAssembler", "LinkExposure")},
    **{n: "mechanical.link.faults" for n in ("Delivery", "FaultInjector", "FaultRecord", "FaultSpec",
                                              "FaultSpecError", "parse_faults")},
    **{n: "mechanical.link.parser" for n in ("CommandResult", "LinkEvent", "LinkParser", "LinkStats", "LinkUpdate")},
    **{n: "mechanical.link.reader" for n in ("LinkError", "LinkReader")},
    **{n: "mechanical.link.emulator" for n in ("DeviceSource", "DeviceTick", "Emulator", "EmulatorError",
                                                "EmulatorHandle", "EmulatorReport", "MemoryPort", "PtyPort",
                                                "SocketServerPort", "UrlPort", "frames_source", "start_emulator",
                                                "twin_source")},
    **{n: "mechanical.link.slitlamp_source" for n in ("EMULATED_CHANNELS", "SlitLampCard", "slitlamp_card_source",
                                                       "slitlamp_description")},
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
