"""The f103rc board layer on the host, against a fake register file (firmware_protocol/stm32/test/
fake_regs_f103rc.c): after board_init every peripheral is configured as RM0008 requires."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from hil_mock.firmware import SOURCE_DIR

CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler")

SYSCLK_HZ = 72_000_000
PCLK1_HZ = 36_000_000
HSE_HZ = 8_000_000
LSI_HZ = 40_000


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Path:
    assert CC is not None
    out = tmp_path_factory.mktemp("fw") / "fake_regs"
    r = subprocess.run(
        [
            CC,
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-DFW_FAKE_REGS",
            f"-I{SOURCE_DIR / 'boards' / 'f103rc'}",
            f"-I{SOURCE_DIR / 'core'}",
            f"-I{SOURCE_DIR.parent / 'c'}",
            "-o",
            str(out),
            str(SOURCE_DIR / "test" / "fake_regs_f103rc.c"),
            str(SOURCE_DIR / "boards" / "f103rc" / "board.c"),
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    return out


def _regs(harness: Path, *args: str) -> dict[str, int]:
    r = subprocess.run([str(harness), *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    return {k: int(v) for k, v in (line.split() for line in r.stdout.splitlines())}


@pytest.fixture(scope="module")
def regs(harness: Path) -> dict[str, int]:
    return _regs(harness, "init")


def _field(v: int, shift: int, width: int) -> int:
    return (v >> shift) & ((1 << width) - 1)


def _pin_mode(regs: dict[str, int], port: str, pin: int) -> int:
    cr = regs[f"GPIO{port}_CRL"] if pin < 8 else regs[f"GPIO{port}_CRH"]
    return _field(cr, (pin % 8) * 4, 4)


def test_clock_tree_hse_pll_72mhz(regs: dict[str, int]) -> None:
    """RM0008 §7.2, §7.3.1-2: HSE on, PLL from HSE x9 = 72 MHz as SYSCLK, APB1 /2 (36 MHz max), APB2 /1,
    ADC /6 (<= 14 MHz), flash with 2 wait states (§3.3.3: 48-72 MHz)."""
    assert regs["init_rc"] == 0
    cr, cfgr = regs["RCC_CR"], regs["RCC_CFGR"]
    assert cr & (1 << 16) and cr & (1 << 24)  # HSEON, PLLON
    assert _field(cfgr, 16, 1) == 1  # PLLSRC = HSE
    assert _field(cfgr, 17, 1) == 0  # PLLXTPRE: HSE not divided
    pllmul = _field(cfgr, 18, 4) + 2
    assert HSE_HZ * pllmul == SYSCLK_HZ
    assert _field(cfgr, 0, 2) == 0b10  # SW = PLL
    assert _field(cfgr, 4, 4) == 0  # AHB /1
    assert _field(cfgr, 8, 3) == 0b100  # APB1 /2
    assert _field(cfgr, 11, 3) == 0  # APB2 /1
    assert SYSCLK_HZ / (2 * (_field(cfgr, 14, 2) + 1)) <= 14e6
    assert _field(regs["FLASH_ACR"], 0, 3) == 2 and regs["FLASH_ACR"] & (1 << 4)


def test_a_dead_crystal_leaves_the_board_off(harness: Path) -> None:
    """Without HSERDY the bounded wait gives up: board_init fails (main then never drives anything)."""
    assert _regs(harness, "hse_fails")["hse_fail_rc"] != 0


def test_peripheral_clock_enables(regs: dict[str, int]) -> None:
    """RM0008 §7.3.6-8: DMA1; AFIO, GPIOA-C, ADC1, TIM8, USART1 on APB2; TIM2-6, I2C1 on APB1."""
    assert regs["RCC_AHBENR"] & 1
    apb2 = regs["RCC_APB2ENR"]
    for bit in (0, 2, 3, 4, 9, 13, 14):
        assert apb2 & (1 << bit), bit
    apb1 = regs["RCC_APB1ENR"]
    for bit in (0, 1, 2, 3, 4, 21):
        assert apb1 & (1 << bit), bit


def test_systick_1khz_and_microsecond_timer(regs: dict[str, int]) -> None:
    """PM0056 §4.5: SysTick on the 72 MHz core clock, reload 72000 - 1; TIM6 (RM0008 §17) at 1 MHz (timer
    clock 2 x PCLK1 = 72 MHz because APB1's prescaler is not 1)."""
    assert SYSCLK_HZ / (regs["SYST_RVR"] + 1) == 1000
    assert regs["SYST_CSR"] == 0b111  # ENABLE, TICKINT, CLKSOURCE = processor clock
    assert 2 * PCLK1_HZ / (regs["TIM6_PSC"] + 1) == 1_000_000
    assert regs["TIM6_CR1"] & 1


def test_usart1_1mbaud_with_dma(regs: dict[str, int]) -> None:
    """RM0008 §27.3.4: USARTDIV = 72 MHz / (16 x 1 Mbaud) = 4.5 -> BRR mantissa 4, fraction 8 (exact).
    §27.3.13 + §13.3.7: DMA1 channel 5 circular RX into the ring, channel 4 TX, idle-line interrupt."""
    brr = regs["USART1_BRR"]
    usartdiv = (brr >> 4) + (brr & 0xF) / 16
    assert SYSCLK_HZ / (16 * usartdiv) == 1_000_000
    cr1 = regs["USART1_CR1"]
    assert cr1 & (1 << 13) and cr1 & (1 << 3) and cr1 & (1 << 2) and cr1 & (1 << 4)  # UE TE RE IDLEIE
    assert regs["USART1_CR3"] & (1 << 6) and regs["USART1_CR3"] & (1 << 7)  # DMAR, DMAT
    ccr = regs["DMA1_CH5_CCR"]
    assert ccr & 1 and ccr & (1 << 5) and ccr & (1 << 7) and not ccr & (1 << 4)  # EN CIRC MINC, P->M
    assert regs["DMA1_CH5_CNDTR"] > 0
    assert regs["DMA1_CH5_CPAR_IS_USART1_DR"] == 1 and regs["DMA1_CH4_CPAR_IS_USART1_DR"] == 1
    assert regs["NVIC_ISER1"] & (1 << (37 - 32))  # USART1 (idle line)
    assert regs["NVIC_ISER0"] & (1 << 14)  # DMA1 channel 4 (TX complete)
    assert _pin_mode(regs, "A", 9) == 0xB  # TX: AF push-pull 50 MHz


@pytest.mark.parametrize("tim", ["TIM5", "TIM2", "TIM3", "TIM4"])
def test_timers_in_encoder_mode(regs: dict[str, int], tim: str) -> None:
    """RM0008 §15.3.12: SMS = 011 (count on both TI1 and TI2 edges: x4), CC1S = CC2S = 01 (inputs on TI1/TI2),
    full 16-bit range, counter enabled."""
    assert _field(regs[f"{tim}_SMCR"], 0, 3) == 0b011
    ccmr1 = regs[f"{tim}_CCMR1"]
    assert _field(ccmr1, 0, 2) == 0b01 and _field(ccmr1, 8, 2) == 0b01
    assert _field(ccmr1, 4, 4) > 0 and _field(ccmr1, 12, 4) > 0  # an input filter against edge noise
    assert regs[f"{tim}_ARR"] == 0xFFFF
    assert regs[f"{tim}_CR1"] & 1


def test_encoder_pins_and_remaps(regs: dict[str, int]) -> None:
    """RM0008 §9.3: TIM2 partial remap 1 (PA15/PB3, needs JTAG off: SWJ_CFG = 010), I2C1 on PB8/PB9."""
    mapr = regs["AFIO_MAPR"]
    assert _field(mapr, 8, 2) == 0b01 and _field(mapr, 24, 3) == 0b010 and mapr & (1 << 1)
    for port, pin in (("A", 0), ("A", 1), ("A", 15), ("B", 3), ("A", 6), ("A", 7), ("B", 6), ("B", 7)):
        assert _pin_mode(regs, port, pin) == 0x4, (port, pin)  # floating input


def test_tim8_four_pwm_channels_at_20khz(regs: dict[str, int]) -> None:
    """RM0008 §14.3.10: PWM mode 1 (OCxM = 110) with preload on CH1-4, outputs enabled, and §14.4.18: the
    advanced timer's main output enable (MOE). f = 72 MHz / ((PSC + 1)(ARR + 1)) >= 16 kHz (inaudible)."""
    f = SYSCLK_HZ / ((regs["TIM8_PSC"] + 1) * (regs["TIM8_ARR"] + 1))
    assert f >= 16_000
    assert f == 20_000
    for reg in ("TIM8_CCMR1", "TIM8_CCMR2"):
        v = regs[reg]
        assert _field(v, 4, 3) == 0b110 and _field(v, 12, 3) == 0b110
        assert v & (1 << 3) and v & (1 << 11)  # OCxPE
        assert _field(v, 0, 2) == 0 and _field(v, 8, 2) == 0  # outputs
    ccer = regs["TIM8_CCER"]
    for ch in range(4):
        assert ccer & (1 << (4 * ch))
    assert regs["TIM8_BDTR"] & (1 << 15)
    assert regs["TIM8_CR1"] & 1 and regs["TIM8_CR1"] & (1 << 7)
    for pin in (6, 7, 8, 9):
        assert _pin_mode(regs, "C", pin) == 0xB
    assert all(regs[f"TIM8_CCR{ch}"] == 0 for ch in range(1, 5))  # no duty at power-on


def test_outputs_duty_direction_and_enable(harness: Path) -> None:
    r = _regs(harness, "outputs", "5000", "-2500", "10000", "0", "1")
    arr = r["TIM8_ARR"] + 1
    assert r["TIM8_CCR1"] == arr // 2 and r["TIM8_CCR2"] == arr // 4 and r["TIM8_CCR3"] == arr
    assert r["TIM8_CCR4"] == 0
    # the last BSRR write is the drivers' enable (PB5 set); direction pins were written before it
    assert r["GPIOB_BSRR"] == 1 << 5
    off = _regs(harness, "outputs", "5000", "-2500", "10000", "0", "0")
    assert all(off[f"TIM8_CCR{ch}"] == 0 for ch in range(1, 5))
    assert off["GPIOB_BSRR"] == 1 << (16 + 5)  # PB5 reset: drivers in standby


def test_i2c1_fast_mode_400khz(regs: dict[str, int]) -> None:
    """RM0008 §26.6.2: FREQ = PCLK1 in MHz; §26.6.8: fast mode, DUTY 0: T = 3 x CCR / PCLK1 -> 400 kHz;
    §26.6.9: TRISE = 300 ns x PCLK1 + 1 (fast-mode maximum rise time)."""
    assert regs["I2C1_CR2"] & 0x3F == PCLK1_HZ // 1_000_000
    ccr = regs["I2C1_CCR"]
    assert ccr & (1 << 15) and not ccr & (1 << 14)
    assert PCLK1_HZ / (3 * (ccr & 0xFFF)) == 400_000
    assert regs["I2C1_TRISE"] == int(300e-9 * PCLK1_HZ) + 1
    assert regs["I2C1_CR1"] & 1
    for pin in (8, 9):
        assert _pin_mode(regs, "B", pin) == 0xF  # AF open-drain


def test_i2c_read_on_a_dead_bus_fails_and_recovers(harness: Path) -> None:
    """No ACK ever comes (the fake bus is dead): the read returns an error instead of hanging, and the
    peripheral is set up again after the bus recovery."""
    r = _regs(harness, "i2c_read")
    assert r["i2c_read_rc"] != 0
    assert r["I2C1_CR1"] == 1 and r["I2C1_CCR"] == (1 << 15) | 30


def test_iwdg_about_100ms(regs: dict[str, int]) -> None:
    """RM0008 §19.3: started (0xCCCC), prescaler and reload written after the unlock key; timeout =
    4 x 2^PR x RLR / f_LSI with the LSI between 30 and 60 kHz."""
    timeout_s = 4 * 2 ** regs["IWDG_PR"] * regs["IWDG_RLR"] / LSI_HZ
    assert 0.05 <= timeout_s <= 0.2
    assert 4 * 2 ** regs["IWDG_PR"] * regs["IWDG_RLR"] / 60_000 > 0.02  # a fast LSI still leaves slack
    assert regs["IWDG_KR"] == 0xAAAA  # last: a reload


def test_supply_adc_channel(regs: dict[str, int]) -> None:
    """RM0008 §11.12: ADC1 converts channel 10 (PC0) continuously."""
    assert regs["ADC1_SQR3"] & 0x1F == 10
    assert regs["ADC1_CR2"] & 0b11 == 0b11  # ADON, CONT
    assert _pin_mode(regs, "C", 0) == 0x0  # analog
