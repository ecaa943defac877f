"""Virtual board: the drive's peripheral models wired for a board and a motor.

:func:`drive_models` builds TIM1 (:class:`~.timers.AdvancedTimer`), the encoder timer
(:class:`~.timers.EncoderTimer`, the board's ``pins.encoder_a`` timer), ADC1
(:class:`~.adc.ADC`, the current sensor on ``pins.current``'s channel) and the bridge
with the motor (:class:`~.bridge.HBridge`, its gates on ``pins.pwm_*``, the direction
pin ``pins.direction`` for a sign-magnitude driver), connected as on the board: the
plant's angle to the encoder's inputs (and its index Z, once a motor revolution, to
``pins.encoder_index`` when the board has one), its current to the ADC channel,
TIM1's outputs through the GPIO to the gates. Pass ``models.peripherals`` to
:class:`~.board.VirtualBoard`.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

from ...model.config import Config
from ...model.sensors import SensorsConfig
from ..boards import Board
from .adc import ADC, current_sensor
from .bridge import HBridge, c_plant_step, encoder_input
from .bus import Peripheral, VBoardError
from .timers import AdvancedTimer, EncoderTimer

__all__ = ["DriveModels", "drive_models", "GATE_ROLES"]

#: TIM1 output -> the board's [pins] role that carries it to the bridge.
GATE_ROLES = {"CH1": "pwm_a_high", "CH1N": "pwm_a_low", "CH2": "pwm_b_high",
              "CH2N": "pwm_b_low"}


class DriveModels(NamedTuple):
    """The drive's models of one board (:func:`drive_models`)."""

    tim1: AdvancedTimer
    encoder: EncoderTimer
    adc: ADC
    bridge: HBridge

    @property
    def peripherals(self) -> tuple[Peripheral, ...]:
        return (self.tim1, self.encoder, self.adc, self.bridge)


def _pin(board: Board, role: str) -> tuple[str, int, int]:
    p = board.pins.get(role)
    if p is None:
        raise VBoardError(f"pins.{role}", f"board {board.name} has no {role} pin: the "
                          "virtual board cannot connect the drive")
    return p.port, p.number, p.af


def drive_models(board: Board, cfg: Config, sensors: SensorsConfig, *,
                 kind: str = "complementary", vbus: float = 24.0,
                 min_deadtime: float = 100e-9, afe_offset: float = 0.0,
                 seed: int | None = 0, x0: Sequence[float] = (0.0, 0.0, 0.0),
                 trip_current: float | None = None, index_offset: int = 0) -> DriveModels:
    """TIM1, the encoder timer, ADC1 and the bridge with the motor of ``cfg``.

    Parameters
    ----------
    board : Board
        Its ``[pins]`` (:mod:`tpgen.target.pins`) place the gates, the encoder inputs,
        the current input and the direction pin.
    cfg : Config
        The plant (:func:`.bridge.c_plant_step`: the C plant of ``cfg``).
    sensors : SensorsConfig
        The encoder (counts per revolution, gear) and the current sensor (full scale,
        offset, gain error, noise); its ``current_full_scale`` must be set.
    kind, vbus, min_deadtime, trip_current, x0
        The bridge (:class:`.bridge.HBridge`).
    afe_offset : float
        The analog front end's offset [V] added to the current sensor's output (what
        the firmware's offset calibration must remove).
    seed : int or None
        The current noise's seed (None: noise-free).
    index_offset : int
        Where the encoder's index lies: Z is high while the quadrature index n (the
        count from θ = 0) has ``n mod encoder_cpr == index_offset`` (0 to cpr - 1), a
        quarter of a line once a motor revolution (:class:`.timers.EncoderTimer`); it
        reaches the timer's channel 3 on ``pins.encoder_index`` (a board without that
        pin: no index input).
    """
    tim = AdvancedTimer()
    gates = {ch: _pin(board, role) for ch, role in GATE_ROLES.items()}
    direction = None
    if kind == "sign-magnitude":
        gates = {"CH1": gates["CH1"]}
        port, n, _ = _pin(board, "direction")
        direction = (lambda: br.bus.pin(port, n).out)
    motor = cfg.servo.motor
    br = HBridge(tim, c_plant_step(cfg), kind=kind, vbus=vbus, ke=motor.Ke,
                 la=motor.La, ra=motor.Ra, min_deadtime=min_deadtime,
                 direction=direction, x0=x0, pins=gates, trip_current=trip_current)
    pins = [_pin(board, "encoder_a"), _pin(board, "encoder_b")]
    index = None
    if "encoder_index" in board.pins:
        pins.append(_pin(board, "encoder_index"))
        index = (sensors.encoder_cpr, index_offset)
    enc = EncoderTimer(board.encoder_timer, encoder_input(br, sensors), pins=tuple(pins),
                       index=index)
    adc = ADC({board.adc_channel: current_sensor(br, sensors, afe_offset=afe_offset,
                                                 seed=seed)})
    return DriveModels(tim, enc, adc, br)
