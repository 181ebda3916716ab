/* Counts the guest instructions a qemu-user process executes (every
 * instruction of every translated block, counted when it runs: an inline
 * add per instruction, QEMU's own "insn" test plugin's inline mode) and
 * prints `instructions=<n>` on stderr when the process exits.
 *
 * Built by scripts/aarch64-instructions.sh with the host's gcc; the plugin
 * API's declarations are in qemu_plugin_api.h. */
#include <stdio.h>

#include "qemu_plugin_api.h"

/* One counter: qemu-user runs the guest's threads on host threads, and the
 * measured programs are single-threaded. */
static uint64_t count;

static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb) {
  (void)id;
  size_t n = qemu_plugin_tb_n_insns(tb);
  for (size_t i = 0; i < n; i++) {
    qemu_plugin_register_vcpu_insn_exec_inline(qemu_plugin_tb_get_insn(tb, i),
                                               QEMU_PLUGIN_INLINE_ADD_U64, &count, 1);
  }
}

static void on_exit_cb(qemu_plugin_id_t id, void *p) {
  (void)id;
  (void)p;
  char line[64];
  snprintf(line, sizeof line, "instructions=%llu\n", (unsigned long long)count);
  qemu_plugin_outs(line);
}

__attribute__((visibility("default"))) int qemu_plugin_install(qemu_plugin_id_t id,
                                                               const struct qemu_info_t *info,
                                                               int argc, char **argv) {
  (void)info;
  (void)argc;
  (void)argv;
  qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
  qemu_plugin_register_atexit_cb(id, on_exit_cb, NULL);
  return 0;
}
