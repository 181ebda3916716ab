/* Counts how often each guest instruction runs (an inline add per
 * instruction into its own counter, keyed by its address) and writes
 * `<hex address> <decimal address> <count>` lines to the file named by the
 * plugin argument `out=FILE` when the guest exits. scripts/profile-cortex-m.sh
 * folds them into functions and source lines. The plugin API's declarations
 * are in qemu_plugin_api.h. */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "qemu_plugin_api.h"

/* Open addressing on the address; the firmware's code is < 2 MiB, so a
 * 2^20-slot table never fills. Slot 0 of `keys` marks an empty slot
 * (address 0 is the vector table, never executed). */
#define SLOTS (1u << 20)
static uint64_t *keys;
static uint64_t *counts;
static char out_path[4096] = "insn_profile.txt";

static uint64_t *counter(uint64_t pc) {
  uint32_t h = (uint32_t)((pc >> 1) * 2654435761u) & (SLOTS - 1);
  while (keys[h] != 0 && keys[h] != pc) h = (h + 1) & (SLOTS - 1);
  keys[h] = pc;
  return &counts[h];
}

static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb) {
  (void)id;
  size_t n = qemu_plugin_tb_n_insns(tb);
  for (size_t i = 0; i < n; i++) {
    struct qemu_plugin_insn *insn = qemu_plugin_tb_get_insn(tb, i);
    qemu_plugin_register_vcpu_insn_exec_inline(insn, QEMU_PLUGIN_INLINE_ADD_U64,
                                               counter(qemu_plugin_insn_vaddr(insn)), 1);
  }
}

static void on_exit_cb(qemu_plugin_id_t id, void *p) {
  (void)id;
  (void)p;
  FILE *f = fopen(out_path, "w");
  if (!f) return;
  for (uint32_t i = 0; i < SLOTS; i++)
    if (keys[i] != 0 && counts[i] != 0)
      fprintf(f, "%llx %llu %llu\n", (unsigned long long)keys[i], (unsigned long long)keys[i],
              (unsigned long long)counts[i]);
  fclose(f);
}

__attribute__((visibility("default"))) int qemu_plugin_install(qemu_plugin_id_t id,
                                                               const struct qemu_info_t *info,
                                                               int argc, char **argv) {
  (void)info;
  for (int i = 0; i < argc; i++)
    if (strncmp(argv[i], "out=", 4) == 0) snprintf(out_path, sizeof out_path, "%s", argv[i] + 4);
  keys = calloc(SLOTS, sizeof *keys);
  counts = calloc(SLOTS, sizeof *counts);
  if (!keys || !counts) return -1;
  qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
  qemu_plugin_register_atexit_cb(id, on_exit_cb, NULL);
  return 0;
}
