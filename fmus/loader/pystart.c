/* bipcons FMU loaders, the part FMI 2.0 (loader.c) and FMI 3.0 (loader3.c) share: bringing up
   Python, pinning a thread state per host thread, opening pythonfmu's library beside the loader.
   Included by both (not compiled on its own): it uses their ``failure`` buffer and the generated
   BIPCONS_* configuration. */

/* Every pythonfmu call takes the GIL with PyGILState_Ensure and gives it back with
   PyGILState_Release. On a thread that has no Python thread state (a host's worker thread:
   libcosim, ecos), Ensure creates one and Release destroys it again, at every call: that churn
   (allocating the state and its frame stack, and unmapping them) cost more than the FMU's own
   work. The first call on such a thread therefore takes the GIL once and releases it with
   PyEval_SaveThread, which keeps the thread state: pythonfmu's Ensure/Release pairs then only
   take and release the GIL. Skipped when the thread holds the GIL already (a host calling from
   Python without releasing it: releasing it here would pull it from under the host). */
typedef int (*gil_check_fn)(void);
typedef int (*gil_ensure_fn)(void);
static gil_check_fn gil_check = NULL;
static gil_ensure_fn gil_ensure = NULL;
static void *(*gil_save)(void) = NULL;
static __thread int pinned = 0;

static void pin_thread_state(void) {
    if (pinned || !gil_save) return;
    pinned = 1;
    if (gil_check()) return;
    gil_ensure();
    gil_save();
}

/* ------------------------------------------------------------------ bringing up Python */
typedef struct {
    char library[PATH_MAX], home[PATH_MAX], program[PATH_MAX], stdlib[PATH_MAX], path[PATH_MAX];
} PyPlace;

static int is_file(const char *p) {
    struct stat st;
    return p[0] && stat(p, &st) == 0 && S_ISREG(st.st_mode);
}

static void copy(char *dst, const char *src) {
    snprintf(dst, PATH_MAX, "%s", src);
}

/* run ``exe -I -c QUERY`` and read key=value lines into ``pl``; 0 or -1 with ``failure`` set */
static int query(const char *exe, PyPlace *pl) {
    int fd[2];
    if (pipe(fd) != 0) {
        snprintf(failure, sizeof failure, "cannot create a pipe (%s)", strerror(errno));
        return -1;
    }
    posix_spawn_file_actions_t fa;
    posix_spawn_file_actions_init(&fa);
    posix_spawn_file_actions_adddup2(&fa, fd[1], 1);
    posix_spawn_file_actions_addclose(&fa, fd[0]);
    posix_spawn_file_actions_addclose(&fa, fd[1]);
    char *argv[] = {(char *)exe, "-I", "-c", (char *)BIPCONS_PY_QUERY, NULL};
    pid_t pid;
    int rc = posix_spawn(&pid, exe, &fa, NULL, argv, environ);
    posix_spawn_file_actions_destroy(&fa);
    close(fd[1]);
    if (rc != 0) {
        close(fd[0]);
        snprintf(failure, sizeof failure, "cannot run %s=%s (%s)", ENV_PYTHON, exe, strerror(rc));
        return -1;
    }
    char buf[16384];
    size_t n = 0;
    ssize_t k;
    while (n + 1 < sizeof buf && (k = read(fd[0], buf + n, sizeof buf - 1 - n)) > 0) n += (size_t)k;
    buf[n] = 0;
    close(fd[0]);
    int status = 0;
    while (waitpid(pid, &status, 0) < 0 && errno == EINTR) {}
    if (!WIFEXITED(status) || WEXITSTATUS(status) != 0) {
        snprintf(failure, sizeof failure, "%s=%s failed to report its library and numpy (exit "
                 "status %d; does it have numpy?)", ENV_PYTHON, exe,
                 WIFEXITED(status) ? WEXITSTATUS(status) : -1);
        return -1;
    }
    memset(pl, 0, sizeof *pl);
    for (char *line = strtok(buf, "\n"); line; line = strtok(NULL, "\n")) {
        char *eq = strchr(line, '=');
        if (!eq) continue;
        *eq = 0;
        const char *v = eq + 1;
        if (!strcmp(line, "library")) copy(pl->library, v);
        else if (!strcmp(line, "home")) copy(pl->home, v);
        else if (!strcmp(line, "program")) copy(pl->program, v);
        else if (!strcmp(line, "stdlib")) copy(pl->stdlib, v);
        else if (!strcmp(line, "path")) copy(pl->path, v);
    }
    if (!pl->library[0]) {
        snprintf(failure, sizeof failure, "%s=%s has no shared libpython (a Python built with "
                 "--enable-shared, or the distribution's libpython3.x package, is needed)", ENV_PYTHON, exe);
        return -1;
    }
    return 0;
}

typedef int (*int_void)(void);
typedef void (*void_int)(int);
typedef void (*void_wchar)(wchar_t *);
typedef wchar_t *(*decode_fn)(const char *, size_t *);
typedef void *(*ptr_void)(void);
typedef void *(*ptr_str)(const char *);
typedef int (*list_insert_fn)(void *, ssize_t, void *);
typedef void (*decref_fn)(void *);

static void *sym(void *h, const char *name, int *missing) {
    void *p = dlsym(h, name);
    if (!p) *missing = 1;
    return p;
}

static void set_flag(void *h, const char *name, int value) {
    int *flag = (int *)dlsym(h, name);      /* deprecated globals: set them where they exist */
    if (flag) *flag = value;
}

static int start_python(void) {
    int_void initialized = (int_void)dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    if (initialized && initialized()) return 0;          /* a Python host: share its interpreter */

    PyPlace pl;
    const char *env = getenv(ENV_PYTHON);
    const char *hint;
    if (env && env[0]) {
        if (query(env, &pl) != 0) return -1;
        hint = "the interpreter named by " ENV_PYTHON;
    } else {
        copy(pl.library, BIPCONS_PY_LIBRARY);
        copy(pl.home, BIPCONS_PY_HOME);
        copy(pl.program, BIPCONS_PY_PROGRAM);
        copy(pl.stdlib, BIPCONS_PY_STDLIB);
        copy(pl.path, BIPCONS_PY_PATH);
        hint = "the interpreter recorded when the FMU was built";
    }
    char landmark[PATH_MAX + 32], numpy[PATH_MAX + 32];
    snprintf(landmark, sizeof landmark, "%s/os.py", pl.stdlib);
    snprintf(numpy, sizeof numpy, "%s/numpy/__init__.py", pl.path);
    const char *missing = !is_file(pl.library) ? pl.library : !is_file(landmark) ? landmark
                        : !is_file(numpy) ? numpy : NULL;
    if (missing) {
        snprintf(failure, sizeof failure, "no Python for this FMU: %s (%s) does not exist; set %s "
                 "to a Python 3 executable that has numpy", missing, hint, ENV_PYTHON);
        return -1;
    }
    void *h = dlopen(pl.library, RTLD_NOW | RTLD_GLOBAL | RTLD_NODELETE);
    if (!h) {
        snprintf(failure, sizeof failure, "cannot load %s (%s): %s; set %s to a Python 3 executable "
                 "that has numpy", pl.library, hint, dlerror(), ENV_PYTHON);
        return -1;
    }
    initialized = (int_void)dlsym(h, "Py_IsInitialized");
    if (initialized && initialized()) return 0;          /* loaded privately by the host, running */
    int miss = 0;
    decode_fn decode = (decode_fn)sym(h, "Py_DecodeLocale", &miss);
    void_wchar set_home = (void_wchar)sym(h, "Py_SetPythonHome", &miss);
    void_wchar set_program = (void_wchar)sym(h, "Py_SetProgramName", &miss);
    void_int init = (void_int)sym(h, "Py_InitializeEx", &miss);
    ptr_str sys_get = (ptr_str)sym(h, "PySys_GetObject", &miss);
    ptr_str from_fs = (ptr_str)sym(h, "PyUnicode_DecodeFSDefault", &miss);
    list_insert_fn insert = (list_insert_fn)sym(h, "PyList_Insert", &miss);
    decref_fn decref = (decref_fn)sym(h, "Py_DecRef", &miss);
    ptr_void save = (ptr_void)sym(h, "PyEval_SaveThread", &miss);
    if (miss) {
        snprintf(failure, sizeof failure, "%s lacks the initialisation functions this loader uses "
                 "(Py_SetPythonHome, Py_SetProgramName, Py_InitializeEx)", pl.library);
        return -1;
    }
    /* the strings must outlive the interpreter: never freed */
    wchar_t *home = decode(pl.home, NULL), *program = decode(pl.program, NULL);
    if (!home || !program) {
        snprintf(failure, sizeof failure, "cannot decode the Python paths %s, %s", pl.home, pl.program);
        return -1;
    }
    set_flag(h, "Py_IgnoreEnvironmentFlag", 1);   /* PYTHONHOME/PYTHONPATH of the host: not ours */
    set_flag(h, "Py_NoSiteFlag", 1);              /* sys.path exactly: stdlib + numpy's folder */
    set_flag(h, "Py_NoUserSiteDirectory", 1);
    set_program(program);
    set_home(home);
    init(0);                                      /* 0: no signal handlers in the host */
    void *path = sys_get("path");                 /* borrowed */
    void *entry = from_fs(pl.path);
    if (!path || !entry || insert(path, 0, entry) != 0) {
        snprintf(failure, sizeof failure, "cannot put %s on sys.path", pl.path);
        return -1;
    }
    decref(entry);
    save();                                       /* release the GIL: pythonfmu takes it per call */
    return 0;
}

/* pythonfmu 0.7 keeps its PyState in a static std::shared_ptr and resets it again from a
   library destructor: at process exit the C++ static destructor (an atexit handler) frees it
   first, and the library destructor (run later, by the dynamic linker) then writes to the freed
   block. That corrupts the heap, and the process aborts later in its exit (numpy's OpenBLAS
   joining its threads: "free(): corrupted unsorted chunks"). Resetting it through pythonfmu's own
   finalizePythonInterpreter() from an atexit handler registered after the library was loaded
   (so it runs before the static destructor) leaves nothing for the destructor to free twice. The
   PyState holds no Python object: the interpreter is not touched. */
static void (*real_release)(void) = NULL;

static void release_pystate(void) {
    if (real_release) real_release();
}

/* pythonfmu's library beside this one: <dir>/<BIPCONS_IDENT>.pythonfmu.so (``path`` gets its
   name); NULL with ``failure`` set */
static void *open_real(char path[PATH_MAX]) {
    Dl_info info;
    if (!dladdr((void *)&open_real, &info) || !info.dli_fname) {
        snprintf(failure, sizeof failure, "cannot find the folder of this library");
        return NULL;
    }
    snprintf(path, PATH_MAX, "%s", info.dli_fname);
    char *slash = strrchr(path, '/');
    size_t dir = slash ? (size_t)(slash - path + 1) : 0;
    snprintf(path + dir, PATH_MAX - dir, "%s.pythonfmu.so", BIPCONS_IDENT);
    void *h = dlopen(path, RTLD_NOW | RTLD_LOCAL | RTLD_NODELETE);
    if (!h) {
        snprintf(failure, sizeof failure, "cannot load pythonfmu's library %s: %s", path, dlerror());
        return NULL;
    }
    return h;
}

/* the exit handler of the comment above, for the library ``h`` */
static void keep_pystate(void *h) {
    real_release = (void (*)(void))dlsym(h, "finalizePythonInterpreter");
    if (real_release) atexit(release_pystate);
}

static void find_gil_functions(void) {
    gil_check = (gil_check_fn)dlsym(RTLD_DEFAULT, "PyGILState_Check");
    gil_ensure = (gil_ensure_fn)dlsym(RTLD_DEFAULT, "PyGILState_Ensure");
    void *save = dlsym(RTLD_DEFAULT, "PyEval_SaveThread");
    if (gil_check && gil_ensure && save) gil_save = (void *(*)(void))save;
}
