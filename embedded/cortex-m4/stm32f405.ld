/* stm32f405.ld -- STM32F405RG (Crazyflie 2.x main MCU, QEMU -M netduinoplus2): 1 MiB flash at
 * 0x08000000 (aliased at 0 at boot), 128 KiB SRAM at 0x20000000. The last STACK_SIZE bytes of
 * SRAM are the main stack; startup.c paints it so that the harness can measure its use. */
MEMORY
{
    FLASH (rx) : ORIGIN = 0x08000000, LENGTH = 1024K
    RAM (rwx)  : ORIGIN = 0x20000000, LENGTH = 128K
}
STACK_SIZE = 16K;
ENTRY(reset_handler)

SECTIONS
{
    .text : {
        KEEP(*(.vectors))
        *(.text*)
        *(.rodata*)
        . = ALIGN(4);
    } > FLASH
    .ARM.exidx : { *(.ARM.exidx*) } > FLASH
    _sidata = LOADADDR(.data);
    .data : {
        _sdata = .;
        *(.data*)
        . = ALIGN(4);
        _edata = .;
    } > RAM AT > FLASH
    .bss (NOLOAD) : {
        _sbss = .;
        *(.bss*)
        *(COMMON)
        . = ALIGN(4);
        _ebss = .;
    } > RAM
    _estack = ORIGIN(RAM) + LENGTH(RAM);
    _sstack = _estack - STACK_SIZE;
    ASSERT(_ebss <= _sstack, "static RAM overlaps the stack")
}
