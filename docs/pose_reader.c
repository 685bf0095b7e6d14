/* Minimal C reader of riftd's shared-memory pose channel (layout: docs/api.md, "Pose channel").
 * cc -O2 -o pose_reader docs/pose_reader.c && ./pose_reader $XDG_RUNTIME_DIR/riftd/riftd.pose */
#include <fcntl.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/stat.h>
#include <unistd.h>

typedef struct { double t, t_host, q[4], w[3]; uint64_t sample_count; uint32_t status, reserved; } pose_t;

int main(int argc, char **argv) {
    int fd = argc > 1 ? open(argv[1], O_RDONLY | O_NOFOLLOW | O_CLOEXEC) : -1;
    if (fd < 0) { perror("open"); return 1; }
    /* Check what was opened, as riftd's clients check the socket's peer: in a shared directory another
     * user could have made the file first and write poses of their choosing into it. */
    struct stat st;
    if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode) || (st.st_uid != getuid() && st.st_uid != 0) ||
        (st.st_mode & 022) || st.st_size < 64 + 16 * 128) {
        fprintf(stderr, "refusing: not a pose segment of yours (owner, mode or size)\n"); return 1;
    }
    const uint8_t *m = mmap(NULL, 64 + 16 * 128, PROT_READ, MAP_SHARED, fd, 0);
    if (m == MAP_FAILED || *(const uint32_t *)m != 0x50544652u || *(const uint16_t *)(m + 4) != 1) {
        fprintf(stderr, "not a riftd pose segment (layout 1)\n"); return 1;
    }
    if (*(const uint32_t *)(m + 28) & 1) { fprintf(stderr, "no writer: the daemon closed it\n"); return 4; }
    for (int tries = 0; tries < 64; tries++) {
        uint64_t n = __atomic_load_n((const uint64_t *)(m + 16), __ATOMIC_ACQUIRE);  /* write_count */
        if (n == 0) { fprintf(stderr, "no pose yet\n"); return 2; }
        const uint8_t *slot = m + 64 + ((n - 1) % 16) * 128;
        uint64_t s0 = __atomic_load_n((const uint64_t *)slot, __ATOMIC_ACQUIRE), sum = 0x9E3779B97F4A7C15ull;
        pose_t p; uint64_t words[11], check;
        memcpy(&p, slot + 8, sizeof p);
        memcpy(&check, slot + 96, 8);
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        if (s0 & 1 || s0 < 2 * n || s0 != __atomic_load_n((const uint64_t *)slot, __ATOMIC_RELAXED)) continue;
        memcpy(words, &p, sizeof words);
        for (int i = 0; i < 11; i++) sum += words[i];
        if (sum != check) continue;  /* torn: never expected past the seqlock */
        printf("%.9f %.17g %.17g %.17g %.17g %.17g %.17g %.17g %llu %u\n", p.t, p.q[0], p.q[1], p.q[2],
               p.q[3], p.w[0], p.w[1], p.w[2], (unsigned long long)p.sample_count, p.status);
        return 0;
    }
    fprintf(stderr, "no stable slot\n"); return 3;
}
