/* pwfs-sim: the reference PWFS simulator's command line (sim_ref/README.md). */
#include <stdio.h>
#include <string.h>
#include "commands.h"
#include "params.h"

static void usage(FILE *f)
{
    fprintf(f,
            "usage: pwfs-sim COMMAND [options]\n"
            "  calibrate --out DIR [--PARAM VALUE ...] [--threads T] [--force]\n"
            "  dataset   --calib DIR --out DIR --frames N (--magnitude M | --noiseless) --seed S\n"
            "            [--fvalue P] [--rms-min-nm A] [--rms-max-nm B] [--shard i/n] [--threads T]\n"
            "            [--save-noiseless] [--save-maps]\n"
            "  dataset   --calib DIR --out DIR --maps MAPS.npy [--frames N] (--magnitude M | --noiseless)\n"
            "            --seed S [--shard i/n] [--threads T] [--save-noiseless] [--save-maps]\n"
            "  noise     --from DIR --out DIR --magnitude M --seed S [--threads T]\n"
            "  merge     --out DIR SHARD_DIR...\n"
            "  frame     --calib DIR --phase OPD.npy --out FRAME.npy [--noiseless] [--monochromatic]\n"
            "            [--magnitude M] [--seed S]\n"
            "parameters (defaults: the paper's configuration):\n");
    pwfs_params d;
    pwfs_params_default(&d);
    for (int i = 0; i < pwfs_params_count(); i++)
        fprintf(f, "  --%-24s %s\n", pwfs_params_name(i), pwfs_params_doc(i));
}

int main(int argc, char **argv)
{
    if (argc < 2 || strcmp(argv[1], "--help") == 0 || strcmp(argv[1], "-h") == 0) {
        usage(argc < 2 ? stderr : stdout);
        return argc < 2 ? 2 : 0;
    }
    const char *cmd = argv[1];
    if (strcmp(cmd, "calibrate") == 0) return pwfs_cmd_calibrate(argc - 2, argv + 2);
    if (strcmp(cmd, "dataset") == 0) return pwfs_cmd_dataset(argc - 2, argv + 2);
    if (strcmp(cmd, "noise") == 0) return pwfs_cmd_noise(argc - 2, argv + 2);
    if (strcmp(cmd, "merge") == 0) return pwfs_cmd_merge(argc - 2, argv + 2);
    if (strcmp(cmd, "frame") == 0) return pwfs_cmd_frame(argc - 2, argv + 2);
    fprintf(stderr, "pwfs-sim: unknown command '%s' (calibrate, dataset, noise, merge, frame)\n", cmd);
    return 2;
}
