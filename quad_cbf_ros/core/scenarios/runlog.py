"""
The per-step log of a scenario run, and its CSV form.

One row per control step; the state is the one the filter used for that
row's command. Columns (SI units, world frame z up, body rates in body)::

    t,x,y,z,vx,vy,vz,qx,qy,qz,qw,p,q,r,
    f_nom,tx_nom,ty_nom,tz_nom,f_safe,tx_safe,ty_safe,tz_safe,slack,status
"""

import csv
from dataclasses import dataclass

import numpy as np

CSV_HEADER = ('t,x,y,z,vx,vy,vz,qx,qy,qz,qw,p,q,r,f_nom,tx_nom,ty_nom,tz_nom,'
              'f_safe,tx_safe,ty_safe,tz_safe,slack,status').split(',')


@dataclass
class RunLog:
    """
    Arrays of a run; N rows.

    Attributes
    ----------
    t : (N,) s
    state : (N, 13) flat states (see core.dynamics)
    u_nom, u_safe : (N, 4) [f_T N, tau N m]
    slack : (N,) m, 0 when the guarantee held
    status : (N,) str, FilterStatus values
    filter_time_s : (N,) wall time of the filter step (NaN if unknown)

    """

    t: np.ndarray
    state: np.ndarray
    u_nom: np.ndarray
    u_safe: np.ndarray
    slack: np.ndarray
    status: np.ndarray
    filter_time_s: np.ndarray

    def __len__(self):
        """Return the number of rows."""
        return len(self.t)

    @classmethod
    def empty(cls):
        """Return a log with no rows."""
        return cls(np.zeros(0), np.zeros((0, 13)), np.zeros((0, 4)),
                   np.zeros((0, 4)), np.zeros(0), np.zeros(0, dtype=object),
                   np.zeros(0))

    def write_csv(self, path):
        """Write the log as CSV with :data:`CSV_HEADER` (repr-exact floats)."""
        with open(path, 'w', newline='', encoding='utf-8') as fh:
            w = csv.writer(fh)
            w.writerow(CSV_HEADER)
            for i in range(len(self.t)):
                row = [repr(float(self.t[i]))]
                row += [repr(float(v)) for v in self.state[i]]
                row += [repr(float(v)) for v in self.u_nom[i]]
                row += [repr(float(v)) for v in self.u_safe[i]]
                row += [repr(float(self.slack[i])), str(self.status[i])]
                w.writerow(row)

    @classmethod
    def read_csv(cls, path):
        """Read a log written by :meth:`write_csv` (filter_time_s is NaN)."""
        with open(path, newline='', encoding='utf-8') as fh:
            rows = list(csv.reader(fh))
        if not rows or rows[0] != CSV_HEADER:
            raise ValueError(f'{path}: not a run log (header mismatch)')
        body = rows[1:]
        num = np.array([[float(v) for v in r[:-1]] for r in body]) \
            if body else np.zeros((0, 23))
        return cls(t=num[:, 0], state=num[:, 1:14], u_nom=num[:, 14:18],
                   u_safe=num[:, 18:22], slack=num[:, 22],
                   status=np.array([r[-1] for r in body], dtype=object),
                   filter_time_s=np.full(len(body), np.nan))
