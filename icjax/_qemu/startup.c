/* Bare-metal start of the STM32F405 (Cortex-M4F) for the embedded test (tests/test_embedded.py),
 * run under QEMU's netduinoplus2 with semihosting: the vector table, the reset handler (copy
 * .data, zero .bss, give the FPU to the program, exit(main())) and fault handlers that report
 * through semihosting and stop QEMU with a failure. */
#include <stdint.h>
#include <stdlib.h>

extern uint32_t _sidata, _sdata, _edata, _sbss, _ebss, _estack;
extern int main(void);

void Reset_Handler(void);
void Fault_Handler(void);
void Default_Handler(void);

/* A semihosting call (BKPT 0xAB): op in r0, argument block in r1. */
static uint32_t semihost(uint32_t op, const void *arg)
{
    register uint32_t r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

static void die(const char *message)
{
    semihost(0x04, message);          /* SYS_WRITE0 */
    semihost(0x18, (void *)0x20023);  /* SYS_EXIT, ADP_Stopped_RunTimeErrorUnknown: QEMU exits 1 */
    for (;;) {
    }
}

void Fault_Handler(void) { die("\nFAULT: HardFault/MemManage/BusFault/UsageFault\n"); }
void Default_Handler(void) { die("\nFAULT: unexpected interrupt\n"); }

typedef void (*vector)(void);
__attribute__((section(".isr_vector"), used)) static const struct {
    void *stack;
    vector handler[15];
} vectors = {
    &_estack, {Reset_Handler, Default_Handler /* NMI */, Fault_Handler /* HardFault */,
    Fault_Handler /* MemManage */, Fault_Handler /* BusFault */, Fault_Handler /* UsageFault */,
    0, 0, 0, 0, Default_Handler /* SVC */, Default_Handler /* DebugMon */, 0,
    Default_Handler /* PendSV */, Default_Handler /* SysTick */},
};

void Reset_Handler(void)
{
    uint32_t *src = &_sidata, *dst;
    for (dst = &_sdata; dst < &_edata;) *dst++ = *src++;
    for (dst = &_sbss; dst < &_ebss;) *dst++ = 0;
    *(volatile uint32_t *)0xE000ED88 |= 0xFu << 20;  /* CPACR: CP10, CP11 full access (the FPU) */
    __asm__ volatile("dsb\n\tisb" ::: "memory");
    exit(main());
}
