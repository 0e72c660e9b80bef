/* The pwfs-sim commands. Each returns the process exit status: 0 success, 2 bad input (one line on
 * stderr, nothing written), 1 failure while running. */
#ifndef PWFS_COMMANDS_H
#define PWFS_COMMANDS_H

int pwfs_cmd_calibrate(int argc, char **argv);
int pwfs_cmd_dataset(int argc, char **argv);
int pwfs_cmd_noise(int argc, char **argv);
int pwfs_cmd_merge(int argc, char **argv);
int pwfs_cmd_frame(int argc, char **argv);

/* Shared by the commands. */
double pwfs_now_s(void);
int pwfs_default_threads(void);
/* Parses a non-negative integer / finite number option value; -1 with err on failure. */
int pwfs_parse_int(const char *flag, const char *s, long min, long max, long *out, char *err,
                   size_t errlen);
int pwfs_parse_double(const char *flag, const char *s, double *out, char *err, size_t errlen);

#endif
